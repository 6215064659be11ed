#!/usr/bin/env python3
"""Greedy decoding of one image + prompt with transformers and with the Rust loader
(`bevvlm generate --json`), compared token by token.

    .venv/bin/python tools/train/parity.py --model models/default --image X.png \
        --prompt "..." [--bevvlm target/release/bevvlm] [--max-new-tokens 96]

Both apply the model directory's chat template with one image, use float32 weights and stop at
the generation config's end tokens. Prints both token id lists, the decoded texts, the max
absolute difference of the first-step logits, and exits non-zero when the tokens differ.
"""

import argparse
import json
import subprocess
import sys
from pathlib import Path

import torch
from PIL import Image
from transformers import AutoProcessor, Qwen2_5_VLForConditionalGeneration, Qwen2VLImageProcessor


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", required=True)
    ap.add_argument("--image", required=True)
    ap.add_argument("--prompt", required=True)
    ap.add_argument("--bevvlm", default="target/release/bevvlm")
    ap.add_argument("--max-new-tokens", type=int, default=96)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    proc = AutoProcessor.from_pretrained(args.model)
    # The PIL image processor (the reference the Rust processor is checked against).
    proc.image_processor = Qwen2VLImageProcessor.from_pretrained(args.model)
    model = Qwen2_5_VLForConditionalGeneration.from_pretrained(
        args.model, dtype=torch.float32, attn_implementation="eager").eval()
    img = Image.open(args.image).convert("RGB")
    messages = [{"role": "user", "content": [{"type": "image"}, {"type": "text", "text": args.prompt}]}]
    text = proc.apply_chat_template(messages, tokenize=False, add_generation_prompt=True)
    inputs = proc(text=[text], images=[img], return_tensors="pt")
    gc = json.loads((Path(args.model) / "generation_config.json").read_text())
    with torch.no_grad():
        out = model.generate(**inputs, max_new_tokens=args.max_new_tokens, do_sample=False,
                             output_logits=True, return_dict_in_generate=True,
                             eos_token_id=gc["eos_token_id"], pad_token_id=gc.get("pad_token_id"))
    hf_ids = out.sequences[0, inputs["input_ids"].shape[1]:].tolist()
    hf_first = out.logits[0][0]
    hf_text = proc.tokenizer.decode(hf_ids, skip_special_tokens=True)

    r = subprocess.run([args.bevvlm, "generate", "--model", args.model, "--image", args.image,
                        "--prompt", args.prompt, "--max-new-tokens", str(args.max_new_tokens), "--json"],
                       capture_output=True, text=True, check=True)
    rs = json.loads(r.stdout.strip().splitlines()[-1])
    same_prompt = rs["prompt_token_ids"] == inputs["input_ids"][0].tolist()
    d = (torch.tensor(rs["first_logits"]) - hf_first).abs().max().item()
    print(f"prompt tokens: {len(rs['prompt_token_ids'])} (identical: {same_prompt})")
    print(f"transformers ({len(hf_ids)} tokens): {hf_ids}\n  {hf_text!r}")
    print(f"rust         ({len(rs['token_ids'])} tokens): {rs['token_ids']}\n  {rs['text']!r}")
    print(f"first-step logits max |diff|: {d:.3e}")
    ok = same_prompt and rs["token_ids"] == hf_ids
    print("MATCH" if ok else "MISMATCH")
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
