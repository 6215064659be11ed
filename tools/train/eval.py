#!/usr/bin/env python3
"""Quick held-out evaluation of a saved model directory with transformers (greedy decoding).

    .venv/bin/python tools/train/eval.py --model models/default --data /work/data/sft_val \
        --count 50 [--json out.json]

`--data` is an `export-sft` directory made with a different seed than the training split (it
needs meta.jsonl). Prints the parse rate and the L2 errors (ST-P3 "average up to t" and UniAD
"at t") of the model and of the constant-velocity baseline (ego velocity x t), overall and per
scenario. Unparseable outputs fall back to constant velocity in the model's numbers (the server
falls back to a baseline too) and are counted separately.
"""

import argparse
import json
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402
import train  # noqa: E402

from transformers import AutoProcessor, Qwen2_5_VLForConditionalGeneration  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", required=True)
    ap.add_argument("--data", required=True)
    ap.add_argument("--count", type=int, default=50)
    ap.add_argument("--batch", type=int, default=25)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", help="write the full result here")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    bj = json.loads((Path(args.model) / "bevvlm.json").read_text())
    proc = AutoProcessor.from_pretrained(args.model)
    tok = proc.tokenizer
    model = Qwen2_5_VLForConditionalGeneration.from_pretrained(
        args.model, dtype=torch.float32, attn_implementation="sdpa").eval()
    common.install_fast_vision_attention()
    gc = json.loads((Path(args.model) / "generation_config.json").read_text())
    eos = gc["eos_token_id"] if isinstance(gc["eos_token_id"], list) else [gc["eos_token_id"]]
    ex = train.Examples(args.data, tok, bj["image_size"], eos[0], args.count)
    t = time.time()
    r = train.greedy_eval(model, ex, tok, torch.device("cpu"), args.count, bj["max_new_tokens"], eos,
                          batch=args.batch)
    r["seconds"] = time.time() - t
    m, cv = r["model"], r["cv"]
    print(f"{args.model} on {args.data}: {r['count']} scenes, {r['parsed']} parsed, {r['seconds']:.0f} s")
    print("                 ST-P3 L2 1s/2s/3s  avg   | UniAD L2 1s/2s/3s  avg")
    for name, v in [("model", m), ("const. velocity", cv)]:
        print(f"{name:16s} " + " ".join(f"{x:5.2f}" for x in v["stp3"]) + f"  {v['stp3_avg']:5.3f} | "
              + " ".join(f"{x:5.2f}" for x in v["uniad"]) + f"  {v['uniad_avg']:5.3f}")
    print(f"ratio model / CV (ST-P3 avg): {r['ratio_stp3_avg']:.3f}")
    for k, v in r["per_scenario"].items():
        print(f"  {k:16s} n={v['n']:3d}  model {v['model_stp3_avg']:5.2f}  CV {v['cv_stp3_avg']:5.2f}")
    for e in r["examples"]:
        print(f"  {e['scene_id']}: target {e['target']}\n  {'':{len(e['scene_id'])}}  model  {e['generated']}")
    if args.json:
        Path(args.json).write_text(json.dumps(r, indent=2) + "\n")


if __name__ == "__main__":
    main()
