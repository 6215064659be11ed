#!/usr/bin/env bash
# Qwen2.5-VL speed: candle (benches/qwen_speed.rs) vs PyTorch (tools/qwen/bench_torch.py) on the
# same random-weight medium checkpoint, one 448x448 image, ~300 prompt tokens, 17 new tokens.
#
#   tools/qwen/bench.sh [DIR] [ROUNDS]
#
# DIR (default target/qwen_bench) is created on the first run. The implementations run in
# alternating rounds (ROUNDS, default 2) so that load from other processes hits both alike;
# the table shows per stage the median over rounds (each run's own figure is the median of
# its 3 repeats) and the minimum, and the end-to-end ratio to PyTorch bf16 and f32 (< 1:
# candle faster). Candle also runs `--weights int8` (int8 decode). On CPUs with AMX or
# AVX512-BF16 candle also runs with its bf16 many-row path (+bf16mm), on f32 weights and on
# the checkpoint's bf16 values (-w-bf16), and int8 uses it (with AVX-512 VNNI also int8's
# prefill dequantized into it, -w-int8-dequant, beside the default int8 x int8); BENCH_BF16MM=0
# skips those.
# RUNS_OUT=FILE keeps the raw JSON lines.
set -euo pipefail
cd "$(dirname "$0")/../.."
DIR=${1:-target/qwen_bench}
ROUNDS=${2:-2}
PY=${PYTHON:-.venv/bin/python}
OUT=$(mktemp -d)
trap 'rm -rf "$OUT"' EXIT

if [ ! -f "$DIR/model.safetensors" ]; then
  "$PY" tools/qwen/bench_torch.py make "$DIR" >&2
fi
cargo bench --bench qwen_speed --no-run >&2
for r in $(seq "$ROUNDS"); do
  echo "round $r/$ROUNDS" >&2
  cargo bench --bench qwen_speed -- "$DIR" --dtype f32 --repeats 3 2>/dev/null | grep '^{' >>"$OUT/runs.jsonl"
  # The bf16 many-row path (AMX or AVX512-BF16; `serve --cpu-matmul auto` where the CPU has
  # one): dense f32 weights, and the checkpoint's bf16 values in place (--weights bf16).
  if [ "${BENCH_BF16MM:-1}" = 1 ] && grep -qE 'amx_bf16|avx512_bf16' /proc/cpuinfo; then
    cargo bench --bench qwen_speed -- "$DIR" --dtype f32 --cpu-matmul bf16 --repeats 3 2>/dev/null | grep '^{' >>"$OUT/runs.jsonl"
    cargo bench --bench qwen_speed -- "$DIR" --dtype f32 --weights bf16 --cpu-matmul bf16 --repeats 3 2>/dev/null | grep '^{' >>"$OUT/runs.jsonl"
    cargo bench --bench qwen_speed -- "$DIR" --dtype f32 --weights int8 --cpu-matmul bf16 --repeats 3 2>/dev/null | grep '^{' >>"$OUT/runs.jsonl"
    # int8's prefill with its weights dequantized into the bf16 path instead of int8 x int8.
    if grep -q avx512_vnni /proc/cpuinfo; then
      cargo bench --bench qwen_speed -- "$DIR" --dtype f32 --weights int8 --cpu-matmul bf16 --int8-prefill dequant --repeats 3 2>/dev/null | grep '^{' >>"$OUT/runs.jsonl"
    fi
  else
    cargo bench --bench qwen_speed -- "$DIR" --dtype f32 --weights int8 --repeats 3 2>/dev/null | grep '^{' >>"$OUT/runs.jsonl"
  fi
  "$PY" tools/qwen/bench_torch.py run "$DIR" --dtype f32 --repeats 3 2>/dev/null | grep '^{' >>"$OUT/runs.jsonl"
  "$PY" tools/qwen/bench_torch.py run "$DIR" --dtype bf16 --repeats 3 2>/dev/null | grep '^{' >>"$OUT/runs.jsonl"
  if [ "${BENCH_CANDLE_BF16:-0}" = 1 ]; then
    cargo bench --bench qwen_speed -- "$DIR" --dtype bf16 --repeats 2 2>/dev/null | grep '^{' >>"$OUT/runs.jsonl"
  fi
done

cp "$OUT/runs.jsonl" "${RUNS_OUT:-/dev/null}" 2>/dev/null || true

"$PY" - "$OUT/runs.jsonl" <<'EOF'
import json, statistics, sys
runs = [json.loads(l) for l in open(sys.argv[1])]
keys = ["vision_s", "prefill_s", "decode_per_token_s", "e2e_s", "peak_rss_mb"]
by = {}
for r in runs:
    by.setdefault(r["impl"], []).append(r)
med = {i: {k: statistics.median(r[k] for r in rs) for k in keys} for i, rs in by.items()}
mins = {i: {k: min(r.get("min", {}).get(k, r[k]) for r in rs) for k in keys} for i, rs in by.items()}
order = [i for i in ["candle-f32", "candle-f32+bf16mm", "candle-f32-w-bf16+bf16mm", "candle-f32-w-int8",
                    "candle-f32-w-int8+bf16mm", "candle-f32-w-int8-dequant+bf16mm", "candle-bf16",
                    "pytorch-f32", "pytorch-bf16"] if i in med]
cols = [("vision_s", "vision (s)"), ("prefill_s", "prefill (s)"),
        ("decode_per_token_s", "decode/token (ms)"), ("e2e_s", "end-to-end (s)"), ("peak_rss_mb", "peak RSS (MB)")]
print(f"prompt tokens: {runs[0]['prompt_tokens']}, new tokens: {runs[0]['new_tokens']}, "
      f"threads: {runs[0]['threads']}, rounds: {max(len(v) for v in by.values())}; median over rounds (min)")
print("| impl | " + " | ".join(c[1] for c in cols) + " | e2e vs PyTorch bf16 | e2e vs PyTorch f32 |")
print("|---" * (len(cols) + 3) + "|")
def fmt(i, k):
    f = 1000 if k == "decode_per_token_s" else 1
    spec = "{:.1f}" if k in ("decode_per_token_s", "peak_rss_mb") else "{:.3f}"
    if k == "peak_rss_mb":
        return spec.format(med[i][k])
    return spec.format(med[i][k] * f) + " (" + spec.format(mins[i][k] * f) + ")"
for i in order:
    ratios = [f"{med[i]['e2e_s'] / med[b]['e2e_s']:.2f}x" if b in med else "-" for b in ["pytorch-bf16", "pytorch-f32"]]
    print(f"| {i} | " + " | ".join(fmt(i, k) for k, _ in cols) + " | " + " | ".join(ratios) + " |")
same = {tuple(r["tokens"]) for r in runs if r["impl"] in ("candle-f32", "pytorch-f32")}
print("greedy tokens identical, candle f32 vs PyTorch f32:", len(same) == 1)
EOF
