"""Linear interpolation of two checkpoints of the same architecture ("model soup", WiSE-FT).

    python tools/train/soup.py A B ALPHA OUT

OUT is a copy of checkpoint directory A (config, tokenizer, bevvlm.json, PCA basis) whose
model.safetensors is (1 - ALPHA) * A + ALPHA * B, tensor by tensor, in A's dtype. Used in issue
11 to test whether a fine-tune and its base mix better than either (they did not reliably:
tools/train/runs/scenes-v4-shipped/eval/soup_*).
"""
import argparse
import os
import shutil

from safetensors.torch import load_file, save_file


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("a", help="checkpoint directory (the base; its other files are copied)")
    ap.add_argument("b", help="checkpoint directory with the same tensor names and shapes")
    ap.add_argument("alpha", type=float, help="weight of B, 0..1")
    ap.add_argument("out", help="output directory")
    args = ap.parse_args()
    if not 0.0 <= args.alpha <= 1.0:
        ap.error("alpha must be in 0..1")
    a = load_file(os.path.join(args.a, "model.safetensors"))
    b = load_file(os.path.join(args.b, "model.safetensors"))
    if a.keys() != b.keys():
        ap.error(f"tensor names differ: {sorted(a.keys() ^ b.keys())[:5]}")
    for k in a:
        if a[k].shape != b[k].shape:
            ap.error(f"{k}: shape {tuple(a[k].shape)} vs {tuple(b[k].shape)}")
    shutil.copytree(args.a, args.out, dirs_exist_ok=True)
    mixed = {k: ((1 - args.alpha) * a[k].float() + args.alpha * b[k].float()).to(a[k].dtype) for k in a}
    save_file(mixed, os.path.join(args.out, "model.safetensors"), metadata={"format": "pt"})
    print(f"wrote {args.out}: {len(mixed)} tensors, alpha {args.alpha}")


if __name__ == "__main__":
    main()
