#!/usr/bin/env bash
# One whole plan on a paper-scale (3B / 7B architecture, random weights) Qwen2.5-VL: candle in
# each weight format (benches/paper_scale.rs) beside PyTorch (tools/qwen/paper_scale.py run),
# the same 448x448 BEV-HD map, the planner's prompt and the same number of generated tokens,
# in alternating rounds. Run it on a quiet machine (nothing else running).
#
#   tools/qwen/paper_scale.sh [DIR] [ROUNDS]
#
# PYTHON (default .venv/bin/python, with tools/qwen/requirements.txt) runs the Python side.
# DIR (default target/paper_3b) is written on the first run (ARCH=3b|7b, ~5 min and 7.5 /
# 16 GB for 3b / 7b). WEIGHTS (default int8,bf16) picks the candle formats, TORCH (default
# bf16; e.g. "bf16 f32") the PyTorch dtypes, PLANS (default 2) the plans per candle process
# (the first is reported as cold, the rest give the median), CPU_MATMUL (default auto, as
# `serve`; f32 or bf16) vision and prefill's matmuls. The table shows, per
# implementation, the median over rounds and its ratio to PyTorch bf16.
set -euo pipefail
cd "$(dirname "$0")/../.."
DIR=${1:-target/paper_3b}
ROUNDS=${2:-1}
PY=${PYTHON:-.venv/bin/python}
WEIGHTS=${WEIGHTS:-int8,bf16}
TORCH=${TORCH:-bf16}
PLANS=${PLANS:-2}
OUT=$(mktemp -d)
trap 'rm -rf "$OUT"' EXIT

if [ ! -f "$DIR/model.safetensors.index.json" ] && [ ! -f "$DIR/model.safetensors" ]; then
  "$PY" tools/qwen/paper_scale.py make "$DIR" --arch "${ARCH:-3b}" >&2
fi
cargo bench --bench paper_scale --no-run >&2
BIN=$(cargo bench --bench paper_scale --no-run --message-format=json 2>/dev/null |
  "$PY" -c 'import json,sys; print([j["executable"] for j in map(json.loads, sys.stdin) if j.get("executable") and "paper_scale" in j["executable"]][0])')
for r in $(seq "$ROUNDS"); do
  echo "round $r/$ROUNDS: candle $WEIGHTS" >&2
  "$BIN" "$DIR" --weights "$WEIGHTS" --plans "$PLANS" --plan-out "$OUT/plan.json" \
    --cpu-matmul "${CPU_MATMUL:-auto}" | grep '^{"impl' >>"$OUT/runs.jsonl"
  for d in $TORCH; do
    echo "round $r/$ROUNDS: pytorch $d" >&2
    "$PY" tools/qwen/paper_scale.py run "$DIR" --plan "$OUT/plan.json" --dtype "$d" 2>/dev/null | grep '^{' >>"$OUT/runs.jsonl"
  done
done
cp "$OUT/runs.jsonl" "${RUNS_OUT:-/dev/null}" 2>/dev/null || true

"$PY" - "$OUT/runs.jsonl" "$OUT/plan.json" <<'EOF'
import json, statistics, sys
runs = [json.loads(l) for l in open(sys.argv[1])]
plan = json.load(open(sys.argv[2]))
by = {}
for r in runs:
    by.setdefault(r["impl"], []).append(r)
keys = ["load_s", "vision_s", "prefill_s", "decode_per_token_s", "e2e_s", "peak_rss_mb"]
med = {i: {k: statistics.median(r[k] for r in rs) for k in keys} for i, rs in by.items()}
base = med.get("pytorch-bf16")
print(f"whole plan: {plan['generated_tokens']} generated tokens, prompt: {plan['prompt']!r}; "
      f"rounds: {len(by.get('pytorch-bf16', runs))}")
print("| impl | load (s) | vision (s) | prefill (s) | decode / token (ms) | end to end (s) | peak RSS (GiB) | weight matrices (GiB) | peak / weights |")
print("|---|---|---|---|---|---|---|---|---|")
for i, m in med.items():
    def cell(k, scale=1.0, fmt="{:.1f}"):
        v = fmt.format(m[k] * scale)
        if base and i != "pytorch-bf16":
            v += f" ({m[k] / base[k]:.2f}x)"
        return v
    w = by[i][0].get("weight_bytes")
    peak = m["peak_rss_mb"] / 1024
    wcells = f"{w / 2**30:.2f} | {peak / (w / 2**30):.2f}x" if w else "- | -"
    print(f"| {i} | {cell('load_s')} | {cell('vision_s')} | {cell('prefill_s')} | "
          f"{cell('decode_per_token_s', 1000, '{:.0f}')} | {cell('e2e_s')} | {peak:.1f} | {wcells} |")
for i, rs in by.items():
    if i.startswith("candle"):
        r = rs[0]
        print(f"{i}: {r['decode_steps']} decoder forwards for {r['generated_tokens']} tokens "
              f"({r['decode_per_forward_s'] * 1000:.0f} ms each), cold plan {r['cold_e2e_s']:.1f} s, "
              f"RSS after load {r['rss_after_load_mb'] / 1024:.1f} GB")
EOF
