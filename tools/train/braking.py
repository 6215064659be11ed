#!/usr/bin/env python3
"""The braking decision of a planner, scene by scene: how often its plan brakes (covers < 80 %
of constant velocity's distance in 3 s, from >= 2 m/s at t = 0) where the ground truth brakes and
where it does not, from `bevvlm eval --scenes-out FILE` and the export's `meta.jsonl` of the same
scenes (for the speed at t = 0). The agreement is to be read against the share of scenes that do
not brake: a planner that never brakes agrees that often.

  python tools/train/braking.py --meta D/sft_sel88/meta.jsonl scenes_a.jsonl scenes_b.jsonl
"""
import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
import common  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--meta", required=True)
    ap.add_argument("scenes", nargs="+")
    args = ap.parse_args()
    meta = {m["scene_id"]: m for m in common.read_jsonl(args.meta)}
    for f in args.scenes:
        tp = fn = fp = tn = 0
        for r in common.read_jsonl(f):
            m = meta[r["scene_id"]]
            g = common.brakes(m, r["ground_truth"])
            if g is None:
                continue
            p = common.brakes(m, r["plan"])
            tp += g and p
            fn += g and not p
            fp += p and not g
            tn += not g and not p
        n = tp + fn + fp + tn
        print(f"{f}: {n} scenes, the ground truth brakes in {100 * (tp + fn) / n:.1f} %; the plan brakes "
              f"in {100 * tp / max(1, tp + fn):.1f} % of those ({tp}/{tp + fn}) and in "
              f"{100 * fp / max(1, fp + tn):.1f} % of the others ({fp}/{fp + tn}); agreement "
              f"{100 * (tp + tn) / n:.1f} % (never braking: {100 * (fp + tn) / n:.1f} %)")


if __name__ == "__main__":
    main()
