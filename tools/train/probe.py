#!/usr/bin/env python3
"""Where does the picture's information stop? A linear probe (ridge regression, chosen on a
split of the training examples) from a trained model's hidden states to the twelve ground-truth
numbers, scored like the planner (ST-P3 average L2) on other scenes.

Feature sets (each with the ego status the prompt gives: speed, acceleration, yaw rate, command,
and a few products of them, so that every probe has what the prompt has):
  status   the status alone: the best a linear plan from the prompt does
  vision   the vision tower's output (the merged image tokens the language model reads)
  image    the language model's last hidden states at the image positions (they see the picture
           and nothing of the prompt)
  last     the last hidden state of the prompt (the position that writes the first output token)

If `vision` / `image` plan far better than `status` on held-out scenes, the picture's
information reaches the language model and the decoder does not use it; if not, the vision
tower does not extract it.

  python tools/train/probe.py --model models/default --train D/sft_train --test D/sft_sel88
"""
import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).parent))
import common  # noqa: E402
from train import AuxHead, Examples  # noqa: E402
from transformers import Qwen2_5_VLForConditionalGeneration, Qwen2_5_VLProcessor  # noqa: E402


def status_features(metas):
    rows = []
    for m in metas:
        v = m["velocity"][0]
        a = m["acceleration"][0]
        w = m["yaw_rate"]
        cmd = [1.0 if m["command"] == c else 0.0 for c in ("go straight", "turn left", "turn right")]
        base = [v / 20, a / 3, w * 10, (v / 20) ** 2, (v / 20) * (a / 3)]
        rows.append(base + cmd + [b * c for b in base[:2] for c in cmd])
    return np.array(rows, dtype=np.float64)


@torch.no_grad()
def extract(model, ex: Examples, image_token_id, pad_id, batch=32):
    feats = {"vision": [], "image": [], "last": []}
    metas = []
    for s in range(0, len(ex), batch):
        idx = list(range(s, min(len(ex), s + batch)))
        # Left padding: the last position is the prompt's last.
        ids, mask, pix, grid = ex.prompt_batch(idx, pad_id)
        o = model(input_ids=ids, attention_mask=mask, pixel_values=pix, image_grid_thw=grid,
                  output_hidden_states=True)
        sel = ids == image_token_id
        b = len(idx)
        feats["vision"].append(o.hidden_states[0][sel].reshape(b, -1).float().numpy())
        feats["image"].append(o.hidden_states[-1][sel].reshape(b, -1).float().numpy())
        feats["last"].append(o.hidden_states[-1][:, -1].float().numpy())
        metas += [ex.items[i]["meta"] for i in idx]
    return {k: np.concatenate(v) for k, v in feats.items()}, metas


def ridge_dual(xtr, ytr, lam):
    """Ridge regression in its dual form (fewer examples than features), with an intercept (the
    features are standardized): returns (w, b) with w = X^T (X X^T + l I)^-1 (y - b)."""
    b = ytr.mean(0)
    k = xtr @ xtr.T
    a = np.linalg.solve(k + lam * np.eye(len(k)), ytr - b)
    return xtr.T @ a, b


def standardize(xtr, *others):
    mu = xtr.mean(0)
    sd = xtr.std(0) + 1e-6
    return [(x - mu) / sd for x in (xtr,) + others]


def plans(y):
    return [[(r[2 * j] * AuxHead.SCALE[0], r[2 * j + 1] * AuxHead.SCALE[1]) for j in range(6)] for r in y]


def brake_accuracy(pred, metas):
    """Share of scenes where the probe's plan and the ground truth agree on 'covers < 80 % of
    constant velocity's distance in 3 s' (the braking decision)."""
    agree = n = 0
    for p, m in zip(pred, metas):
        g = common.brakes(m, m["ground_truth"])
        if g is None:
            continue
        n += 1
        agree += common.brakes(m, p) == g
    return agree / max(1, n), n


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", required=True)
    ap.add_argument("--train", required=True)
    ap.add_argument("--test", required=True)
    ap.add_argument("--train-count", type=int, default=3000)
    ap.add_argument("--image-size", type=int, default=224)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json-out", default=None)
    ap.add_argument("--cache", default=None, help="also write the features to this .npz")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    proc = Qwen2_5_VLProcessor.from_pretrained(args.model)
    tok = proc.tokenizer
    eos = tok.convert_tokens_to_ids("<|im_end|>")
    pad = tok.convert_tokens_to_ids("<|endoftext|>")
    model = Qwen2_5_VLForConditionalGeneration.from_pretrained(args.model, dtype=torch.float32,
                                                               attn_implementation="sdpa").eval()
    itok = model.config.image_token_id
    t0 = time.time()
    tr = Examples(args.train, tok, args.image_size, eos, limit=args.train_count)
    te = Examples(args.test, tok, args.image_size, eos)
    ftr, mtr = extract(model, tr, itok, pad)
    fte, mte = extract(model, te, itok, pad)
    if args.cache:
        np.savez(args.cache, **{f"tr_{k}": v for k, v in ftr.items()}, **{f"te_{k}": v for k, v in fte.items()})
    print(f"features in {time.time() - t0:.0f} s", flush=True)
    ytr = AuxHead.targets(mtr).numpy().astype(np.float64)
    gte = [m["ground_truth"] for m in mte]
    str_, ste = status_features(mtr), status_features(mte)
    n_fit = int(0.8 * len(ytr))
    results = {}
    for name in ("status", "vision", "image", "last"):
        if name == "status":
            xtr, xte = str_, ste
        else:
            xtr = np.concatenate([ftr[name].astype(np.float64), str_], 1)
            xte = np.concatenate([fte[name].astype(np.float64), ste], 1)
        xtr, xte = standardize(xtr, xte)
        # The status columns count as much as the picture's: scale them up to the picture's
        # total variance (otherwise 13 columns drown among 16k).
        if name != "status":
            s = np.sqrt((xtr.shape[1] - str_.shape[1]) / str_.shape[1])
            xtr[:, -str_.shape[1]:] *= s
            xte[:, -str_.shape[1]:] *= s
        best = None
        for lam in [1e-3, 1e-2, 1e-1, 1, 10, 100, 1e3]:
            lam_s = lam * xtr.shape[1] / 100.0
            w, b = ridge_dual(xtr[:n_fit], ytr[:n_fit], lam_s)
            l2 = common.l2_metrics(plans(xtr[n_fit:] @ w + b), [m["ground_truth"] for m in mtr[n_fit:]])["stp3_avg"]
            if best is None or l2 < best[0]:
                best = (l2, lam_s)
        w, b = ridge_dual(xtr, ytr, best[1])
        pred = plans(xte @ w + b)
        l2 = common.l2_metrics(pred, gte)
        acc, n = brake_accuracy(pred, mte)
        results[name] = {"stp3_avg": l2["stp3_avg"], "val_stp3_avg": best[0], "lambda": best[1],
                         "brake_agreement": acc, "brake_scenes": n}
        print(f"{name:7s} held-out ST-P3 avg L2 {l2['stp3_avg']:.3f} m (fit split {best[0]:.3f}, "
              f"lambda {best[1]:.3g}); braking decision agrees with the ground truth on "
              f"{100 * acc:.1f} % of {n} scenes", flush=True)
    if args.json_out:
        Path(args.json_out).write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
