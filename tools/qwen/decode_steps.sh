#!/usr/bin/env bash
# Single-token decode steps on the 3B-architecture checkpoint: llama.cpp (llama-bench, the
# GGUF of the same text weights) beside `bevvlm generate --weights int8 / int4` (64 greedy
# tokens, no grammar, after the planner's prompt with a 448 x 448 frame: ~337 tokens in the
# KV cache), alternating, ROUNDS rounds. Prints one JSON line per run.
#
#   tools/qwen/decode_steps.sh CKPT FRAME.png [LLAMA_WORK GGUF]    (env ROUNDS=2 FORMATS="int8 int4")
#
# FRAME.png: e.g. the image `cargo bench --bench paper_scale -- CKPT --plan-out F` writes.
# LLAMA_WORK / GGUF: see tools/qwen/llama_cpp.py (build, gguf); without them llama.cpp is skipped.
set -euo pipefail
CKPT=$1 FRAME=$2 WORK=${3:-} GGUF=${4:-}
ROUNDS=${ROUNDS:-2} FORMATS=${FORMATS:-"int8 int4"}
PY=${PY:-/work/venv-train/bin/python}
B=${B:-target/release/bevvlm}
P="BEV-HD map, ego at the centre facing right. Speed 18.0 m/s, acceleration 0.6 m/s2, yaw rate 0.00 rad/s, command: go straight. Plan six (x, y) waypoints, 0.5 s apart."
for r in $(seq "$ROUNDS"); do
  echo "{\"round\": $r, \"loadavg\": \"$(cut -d' ' -f1-3 /proc/loadavg)\"}"
  if [ -n "$GGUF" ]; then
    "$PY" tools/qwen/llama_cpp.py bench "$WORK" "$GGUF" --depth 330 --tokens 64 --reps 3
  fi
  for w in $FORMATS; do
    "$B" generate --model "$CKPT" --weights "$w" --image "$FRAME" --prompt "$P" --max-new-tokens 64 --json 2>/dev/null \
      | python3 -c "import json,sys; d=json.load(sys.stdin); t=d['timings']; n=len(d['token_ids']); print(json.dumps({'impl':'candle-$w','prompt_tokens':len(d['prompt_token_ids']),'new_tokens':n,'decode_ms_per_step':t['decode_ms']/(n-1),**t}))"
  done
done
