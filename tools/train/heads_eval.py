#!/usr/bin/env python3
"""Held-out scores of a run's training-only heads, read from its checkpoint (`<out>/checkpoint/
state.pt`: the model and the heads at the same step):
  BrakeAux        accuracy of its braking decision (from the picture and the status) against
                  the ground truth, beside the share that does not brake (never braking's)
  PerceptionAux   ROC AUC of its highest "in the ego's way" cell for "an agent is in the way"
                  and for "the ground truth brakes" (needs meta.jsonl with agents)
  DecisionAux     accuracy and AUC of its braking logit (read where the first waypoint token is
                  written)

  python tools/train/heads_eval.py --model MODEL_DIR --state OUT/checkpoint/state.pt \\
      --data D/sft_sel88 [--data D/sft_train --limit 400]
"""
import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).parent))
from train import BrakeAux, DecisionAux, Examples, PerceptionAux, VisionAux  # noqa: E402
from transformers import Qwen2_5_VLForConditionalGeneration, Qwen2_5_VLProcessor  # noqa: E402


def auc(y, p):
    pos, neg = p[y == 1], p[y == 0]
    if len(pos) == 0 or len(neg) == 0:
        return float("nan")
    return float((pos[:, None] > neg[None, :]).mean() + 0.5 * (pos[:, None] == neg[None, :]).mean())


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", required=True, help="a model dir (tokenizer and config)")
    ap.add_argument("--state", required=True)
    ap.add_argument("--data", action="append", required=True)
    ap.add_argument("--limit", type=int, default=0)
    ap.add_argument("--image-size", type=int, default=224)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    tok = Qwen2_5_VLProcessor.from_pretrained(args.model).tokenizer
    model = Qwen2_5_VLForConditionalGeneration.from_pretrained(args.model, dtype=torch.float32,
                                                               attn_implementation="sdpa").eval()
    st = torch.load(args.state, map_location="cpu", weights_only=False)
    model.load_state_dict(st["model"])
    hidden = model.config.get_text_config().hidden_size
    baux = paux = daux = None
    if st.get("daux") is not None:
        daux = DecisionAux(hidden)
        daux.load_state_dict(st["daux"])
        daux.eval()
    if st.get("baux") is not None:
        baux = BrakeAux(hidden)
        baux.load_state_dict(st["baux"])
        baux.eval()
    if st.get("paux") is not None:
        paux = PerceptionAux(hidden)
        paux.load_state_dict(st["paux"])
        paux.eval()
    eos = tok.convert_tokens_to_ids("<|im_end|>")
    pad = tok.convert_tokens_to_ids("<|endoftext|>")
    itok = model.config.image_token_id
    print(f"step {st['step']}", flush=True)
    for d in args.data:
        ex = Examples(d, tok, args.image_size, eos, limit=args.limit, perception=paux is not None)
        logit, dlogit, y, mask, way_t, way_p = [], [], [], [], [], []
        for s in range(0, len(ex), 25):
            idx = list(range(s, min(len(ex), s + 25)))
            b = ex.batch(idx, pad)
            metas = [ex.meta(i) for i in idx]
            with torch.no_grad():
                o = model(input_ids=b["input_ids"], attention_mask=b["attention_mask"],
                          pixel_values=b["pixel_values"], image_grid_thw=b["image_grid_thw"],
                          output_hidden_states=True)
                hl = o.hidden_states[-1]
                if baux is not None:
                    logit.append(baux.logits(hl, b["input_ids"], itok, VisionAux.status(metas)).numpy())
                if daux is not None:
                    dlogit.append(daux.predict(hl, b["labels"])[:, 0].numpy())
                if paux is not None:
                    p = torch.sigmoid(paux.predict(paux.lm, hl, b["input_ids"], itok))
                    t = paux.token_targets(ex.perception_batch(idx))
                    way_p.append(p[..., 3].flatten(1).amax(1).numpy())
                    way_t.append((t[..., 3].flatten(1).amax(1) > 0.3).float().numpy())
            yy, mm = BrakeAux.labels(metas)
            y.append(yy.numpy())
            mask.append(mm.numpy())
        y, mask = np.concatenate(y), np.concatenate(mask).astype(bool)
        line = f"{d}: {len(ex)} scenes, {mask.sum()} from >= 2 m/s, the ground truth brakes in {100 * y[mask].mean():.1f} %"
        if baux is not None:
            lg = np.concatenate(logit)
            acc = ((lg[mask] > 0) == (y[mask] > 0.5)).mean()
            line += (f"; BrakeAux accuracy {100 * acc:.1f} % (never braking {100 * (1 - y[mask].mean()):.1f} %), "
                     f"AUC {auc(y[mask], lg[mask]):.3f}")
        if daux is not None:
            lg = np.concatenate(dlogit)
            acc = ((lg[mask] > 0) == (y[mask] > 0.5)).mean()
            line += f"; DecisionAux accuracy {100 * acc:.1f} %, AUC {auc(y[mask], lg[mask]):.3f}"
        if paux is not None:
            wp, wt = np.concatenate(way_p), np.concatenate(way_t)
            line += (f"; PerceptionAux 'in the way' AUC {auc(wt, wp):.3f} (an agent in the way in "
                     f"{100 * wt.mean():.0f} %), for the braking {auc(y[mask], wp[mask]):.3f}")
        print(line, flush=True)


if __name__ == "__main__":
    main()
