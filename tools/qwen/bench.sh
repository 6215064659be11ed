#!/usr/bin/env bash
# Qwen2.5-VL speed: candle (benches/qwen_speed.rs) vs PyTorch (tools/qwen/bench_torch.py) on the
# same random-weight medium checkpoint, one 448x448 image, ~300 prompt tokens, 17 new tokens.
#
#   tools/qwen/bench.sh [DIR] [ROUNDS]
#
# DIR (default target/qwen_bench) is created on the first run. The implementations run in
# alternating rounds (ROUNDS, default 2) so that load from other processes hits both alike;
# the table shows the best (minimum) time per stage over all runs, and the ratio candle/PyTorch
# f32 (< 1: candle faster). On CPUs with AMX or AVX512-BF16 candle also runs with its bf16
# many-row path (+bf16mm), on f32 weights and on the checkpoint's bf16 values (-w-bf16);
# BENCH_BF16MM=0 skips those.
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
  fi
  "$PY" tools/qwen/bench_torch.py run "$DIR" --dtype f32 --repeats 3 2>/dev/null | grep '^{' >>"$OUT/runs.jsonl"
  "$PY" tools/qwen/bench_torch.py run "$DIR" --dtype bf16 --repeats 3 2>/dev/null | grep '^{' >>"$OUT/runs.jsonl"
  if [ "${BENCH_CANDLE_BF16:-0}" = 1 ]; then
    cargo bench --bench qwen_speed -- "$DIR" --dtype bf16 --repeats 2 2>/dev/null | grep '^{' >>"$OUT/runs.jsonl"
  fi
done

"$PY" - "$OUT/runs.jsonl" <<'EOF'
import json, sys
runs = [json.loads(l) for l in open(sys.argv[1])]
best = {}
for r in runs:
    b = best.setdefault(r["impl"], dict(r))
    for k in ["vision_s", "prefill_s", "decode_per_token_s", "e2e_s", "peak_rss_mb", "generate_s"]:
        if k not in r:
            continue
        v = r.get("min", {}).get(k, r[k]) if k != "peak_rss_mb" else r[k]
        b[k] = min(b.get(k, v), v, r[k])
base = best.get("pytorch-f32")
order = [i for i in ["candle-f32", "candle-f32+bf16mm", "candle-f32-w-bf16+bf16mm", "candle-bf16",
                    "pytorch-f32", "pytorch-bf16"] if i in best]
cols = [("vision_s", "vision (s)"), ("prefill_s", "prefill (s)"),
        ("decode_per_token_s", "decode/token (ms)"), ("e2e_s", "end-to-end (s)"), ("peak_rss_mb", "peak RSS (MB)")]
print(f"prompt tokens: {runs[0]['prompt_tokens']}, new tokens: {runs[0]['new_tokens']}, "
      f"threads: {runs[0]['threads']}, runs: {len(runs)} (best of each)")
print("| impl | " + " | ".join(c[1] for c in cols) + " | transformers generate() (s) | e2e vs PyTorch f32 |")
print("|---" * (len(cols) + 3) + "|")
for i in order:
    b = best[i]
    cells = []
    for k, _ in cols:
        v = b[k] * (1000 if k == "decode_per_token_s" else 1)
        cells.append(f"{v:.1f}" if k in ("decode_per_token_s", "peak_rss_mb") else f"{v:.3f}")
    ratio = f"{b['e2e_s'] / base['e2e_s']:.2f}x" if base else "-"
    gen = f"{b['generate_s']:.3f}" if "generate_s" in b else "-"
    print(f"| {i} | " + " | ".join(cells) + f" | {gen} | {ratio} |")
if base:
    print()
    print("per-stage ratio candle-f32 / pytorch-f32:", ", ".join(
        f"{k.replace('_s', '')} {best['candle-f32'][k] / base[k]:.2f}" for k, _ in cols[:4]) if "candle-f32" in best else "")
same = {tuple(r["tokens"]) for r in runs if r["impl"].endswith("f32")}
print("greedy tokens identical across f32 implementations:", len(same) == 1)
EOF
