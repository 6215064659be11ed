#!/usr/bin/env python3
"""How far Q8_0 weight quantization alone moves the tiny fixture's logits in transformers.

    python tools/qwen/q8_fake_quant.py

Rounds every 2-D language-model weight (decoder linears, tied embedding / LM head) of
tests/fixtures/qwen/tied to int8 blocks of 32 with an f16 scale and dequantizes it back, runs a
random 40-token text prompt through both models and prints the largest logit change relative
to the largest logit: the scale of error `--weights int8` must show (tests/int8_parity.rs).
"""
import torch, json
from transformers import Qwen2_5_VLForConditionalGeneration
torch.manual_seed(0)
m = Qwen2_5_VLForConditionalGeneration.from_pretrained("tests/fixtures/qwen/tied", torch_dtype=torch.float32).eval()
ids = torch.randint(0, 900, (1, 40))
with torch.no_grad():
    ref = m(input_ids=ids).logits[0]
def fq(w):
    n, k = w.shape
    wb = w.reshape(n, k // 32, 32)
    d = (wb.abs().amax(-1, keepdim=True) / 127).half().float()
    q = torch.where(d > 0, (wb / d).round().clamp(-127, 127), torch.zeros_like(wb))
    return (q * d).reshape(n, k)
with torch.no_grad():
    for name, p in m.named_parameters():
        if ("language_model" in name or "embed_tokens" in name or "lm_head" in name) and p.dim() == 2:
            p.copy_(fq(p))
    got = m(input_ids=ids).logits[0]
d = (got - ref).abs().max().item(); s = ref.abs().max().item()
print(f"fake-quant weights (Q8_0, f16 scale): max |dlogit| {d:.3e} of max |logit| {s:.3f} = {100*d/s:.2f} %")
