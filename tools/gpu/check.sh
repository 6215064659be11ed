#!/usr/bin/env bash
# The GPU check of issue 14: build with `cuda`, HF parity and batched parity on the device,
# the planner's per-stage times at batch 1 / 8 and a short `bevvlm loadtest` against
# `serve --device cuda` for the medium random checkpoint and a Qwen2.5-VL-3B-architecture
# random checkpoint, GPU memory; one JSON + Markdown summary.
#
#   tools/gpu/check.sh [--device cuda|cpu] [--out DIR] [--no-build] [--quick]
#
#   --device cpu   the same steps on the CPU (a dry run of this script on a machine without a
#                  GPU: f32, the 3B widths at 1 text layer / 1 vision block / 4096-token LM
#                  head, short loadtests)
#   --out DIR      where everything goes (default target/gpu-check/<device>)
#   --no-build     use the binaries already built (e.g. copied onto a GPU machine that has no
#                  network: target/cuda/release/{bevvlm,examples/gpu_check} and the test
#                  executables; CUDA_ROOT or LD_LIBRARY_PATH must reach the CUDA libraries)
#   --quick        shorter loadtests and fewer repetitions
#
# Environment: CHECK_DTYPE (dtype served and benchmarked: bf16 on cuda, f32 on cpu),
# LOADTEST_S (seconds per loadtest level, default 10; --quick 3), CHECK_3B=0 (skip the 3B
# checkpoint), CUDA_COMPUTE_CAP (default 80, see tools/cuda/build.sh), BEVVLM_CUDA_VENV.
#
# Tolerances (tests/qwen_parity.rs, tests/batch_parity.rs): f32 on the device, as on the CPU:
# vision output and logits within 1e-4 (max abs diff) of transformers, greedy tokens exact,
# batched = one by one (tokens exact, first logits 1e-4); bf16: vision output and prefill
# logits within 5% of the largest reference magnitude, greedy token agreement reported.
#
# Every step is recorded in DIR/steps.jsonl (name, status, seconds, log); a failing step does
# not stop the later ones; the exit status is non-zero if any step failed. The summary is
# DIR/summary.json and DIR/summary.md (tools/gpu/summary.py).
set -uo pipefail

ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)
cd "$ROOT" || exit 1
DEVICE=cuda
OUT=""
BUILD=1
QUICK=0
while [ $# -gt 0 ]; do
  case $1 in
    --device) DEVICE=$2; shift 2 ;;
    --out) OUT=$2; shift 2 ;;
    --no-build) BUILD=0; shift ;;
    --quick) QUICK=1; shift ;;
    -h | --help) sed -n '2,32p' "$0"; exit 0 ;;
    *) echo "unknown option $1" >&2; exit 2 ;;
  esac
done
case $DEVICE in cuda | cuda:* | cpu) ;; *) echo "--device cuda|cpu" >&2; exit 2 ;; esac
OUT=${OUT:-target/gpu-check/${DEVICE%%:*}}
mkdir -p "$OUT/logs" "$OUT/models"
OUT=$(cd "$OUT" && pwd)
: >"$OUT/steps.jsonl"

if [ "$DEVICE" = cpu ]; then
  FEATURES=()
  export CARGO_TARGET_DIR=${CARGO_TARGET_DIR:-target}
  DTYPE=${CHECK_DTYPE:-f32}
  LOADTEST_S=${LOADTEST_S:-3}
  REPS=1
  SHRINK_3B=(--text-layers 1 --vision-depth 1 --vocab 4096)
else
  FEATURES=(--features cuda)
  export CARGO_TARGET_DIR=${CARGO_TARGET_DIR:-target/cuda}
  DTYPE=${CHECK_DTYPE:-bf16}
  LOADTEST_S=${LOADTEST_S:-10}
  REPS=3
  SHRINK_3B=()
fi
if [ "$QUICK" = 1 ]; then
  LOADTEST_S=${LOADTEST_S_QUICK:-3}
  REPS=1
fi
BIN=$CARGO_TARGET_DIR/release/bevvlm
HELPER=$CARGO_TARGET_DIR/release/examples/gpu_check
failures=0

now() { date +%s.%N; }
# step NAME CMD...: runs CMD with its output in logs/NAME.log and records the outcome.
step() {
  local name=$1
  shift
  local log="$OUT/logs/$name.log" t0 t1 rc=0
  printf '\n=== %s (%s)\n' "$name" "$(date +%T)"
  t0=$(now)
  "$@" >"$log" 2>&1 || rc=$?
  t1=$(now)
  local secs
  secs=$(awk -v a="$t0" -v b="$t1" 'BEGIN { printf "%.1f", b - a }')
  local status=ok
  if [ "$rc" -ne 0 ]; then
    status=failed
    failures=$((failures + 1))
    tail -n 30 "$log" | sed 's/^/    /'
  fi
  echo "    $status in ${secs}s (log: $log)"
  printf '{"name":"%s","status":"%s","rc":%d,"seconds":%s,"log":"%s"}\n' \
    "$name" "$status" "$rc" "$secs" "$log" >>"$OUT/steps.jsonl"
  return "$rc"
}

# ---- machine -------------------------------------------------------------------------------
{
  echo "{"
  echo "  \"device\": \"$DEVICE\", \"dtype\": \"$DTYPE\", \"loadtest_s\": $LOADTEST_S, \"reps\": $REPS,"
  echo "  \"commit\": \"$(git rev-parse --short HEAD 2>/dev/null || echo unknown)\","
  echo "  \"cpu\": \"$(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | sed 's/^ *//;s/"//g')\","
  echo "  \"cores\": $(nproc),"
  if [ "$DEVICE" != cpu ] && command -v nvidia-smi >/dev/null; then
    echo "  \"gpu\": \"$(nvidia-smi --query-gpu=name,driver_version,memory.total,compute_cap \
      --format=csv,noheader -i 0 | sed 's/"//g')\","
  else
    echo "  \"gpu\": null,"
  fi
  echo "  \"date\": \"$(date -u +%FT%TZ)\""
  echo "}"
} >"$OUT/machine.json"
cat "$OUT/machine.json"

# ---- build ---------------------------------------------------------------------------------
if [ "$DEVICE" != cpu ] && [ "$BUILD" = 1 ]; then
  # The CUDA toolkit wheels and the exports of tools/cuda/build.sh (nvcc, stubs, RUSTFLAGS).
  env_file="$OUT/cuda-env.sh"
  if step cuda-toolkit bash -c "tools/cuda/build.sh env >'$env_file'"; then
    # shellcheck disable=SC1090
    . "$env_file"
  fi
fi
if [ -n "${CUDA_ROOT:-}" ]; then
  export LD_LIBRARY_PATH="$CUDA_ROOT/lib${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
fi
if [ "$BUILD" = 1 ]; then
  step build cargo build --release --locked "${FEATURES[@]}" --bin bevvlm --example gpu_check
  step build-tests cargo test --release --locked "${FEATURES[@]}" --no-run \
    --test qwen_parity --test batch_parity
fi
if [ "$DEVICE" != cpu ] && [ -x "$BIN" ]; then
  step linkage bash -c "readelf -d '$BIN' | grep -E 'NEEDED|RPATH|RUNPATH'; ldd '$BIN'"
fi

# ---- parity on the device -------------------------------------------------------------------
# `cargo test` reuses the executables built above (same profile, features and env); with
# --no-build the newest test executable is run directly (its fixtures path is the one it was
# built at: build it at the same path).
parity() { # dtype test filter
  local exe
  if [ "$BUILD" = 1 ]; then
    BEVVLM_TEST_DEVICE=$DEVICE BEVVLM_TEST_DTYPE=$1 \
      cargo test --release --locked "${FEATURES[@]}" --test "$2" -- --test-threads 1 --nocapture ${3:+"$3"}
  else
    exe=$(find "$CARGO_TARGET_DIR/release/deps" -maxdepth 1 -type f -executable -name "$2-*" \
      -printf '%T@ %p\n' | sort -n | tail -1 | cut -d' ' -f2-)
    [ -n "$exe" ] || { echo "no $2 test executable in $CARGO_TARGET_DIR/release/deps"; return 1; }
    BEVVLM_TEST_DEVICE=$DEVICE BEVVLM_TEST_DTYPE=$1 "$exe" --test-threads 1 --nocapture ${3:+"$3"}
  fi
}
step parity-f32 parity f32 qwen_parity ""
step batch-parity-f32 parity f32 batch_parity ""
step parity-bf16 parity bf16 qwen_parity parity_

# ---- checkpoints ----------------------------------------------------------------------------
MODELS=(medium)
[ "${CHECK_3B:-1}" = 1 ] && MODELS+=(3b)
for m in "${MODELS[@]}"; do
  dir="$OUT/models/$m"
  extra=()
  [ "$m" = 3b ] && extra=("${SHRINK_3B[@]}")
  if [ ! -f "$dir/model.safetensors" ]; then
    step "make-$m" "$HELPER" make-random --arch "$m" --dtype "$DTYPE" "${extra[@]}" "$dir"
  fi
done

# GPU memory: the largest memory.used seen while a step runs (sampled every 0.5 s).
mem_watch_start() { # file
  MEM_PID=""
  if [ "$DEVICE" != cpu ] && command -v nvidia-smi >/dev/null; then
    (while true; do
      nvidia-smi --query-gpu=memory.used --format=csv,noheader,nounits -i 0 2>/dev/null
      sleep 0.5
    done) >"$1" &
    MEM_PID=$!
  else
    : >"$1"
  fi
}
mem_watch_stop() {
  if [ -n "${MEM_PID:-}" ]; then
    kill "$MEM_PID" 2>/dev/null || true
    wait "$MEM_PID" 2>/dev/null || true
  fi
  MEM_PID=""
}

free_ports() {
  python3 -c '
import socket
a, b = socket.socket(), socket.socket()
a.bind(("127.0.0.1", 0)); b.bind(("127.0.0.1", 0))
print(a.getsockname()[1], b.getsockname()[1])'
}

# serve + loadtest: the server in the background, a readiness poll through `bevvlm plan`, then
# closed-loop concurrency 1 and 8; the server is stopped (SIGTERM) whatever happens.
serve_and_load() ( # model-dir name
  set -uo pipefail
  local dir=$1 name=$2 ports grpc metrics pid rc=0
  ports=$(free_ports)
  read -r grpc metrics <<<"$ports"
  "$BIN" serve --planner vlm --model "$dir" --device "$DEVICE" --dtype "$DTYPE" \
    --grpc-addr "127.0.0.1:$grpc" --metrics-addr "127.0.0.1:$metrics" \
    --max-batch-size 8 --drain-timeout-s 5 >"$OUT/logs/serve-$name.log" 2>&1 &
  pid=$!
  trap 'kill -TERM $pid 2>/dev/null; wait $pid 2>/dev/null' EXIT
  local ready=0
  for _ in $(seq 1 600); do
    kill -0 "$pid" 2>/dev/null || { echo "server exited"; cat "$OUT/logs/serve-$name.log"; return 1; }
    if "$BIN" plan --addr "http://127.0.0.1:$grpc" --synth straight:1 --timeout-s 120 \
      >"$OUT/plan-$name.txt" 2>&1; then
      ready=1
      break
    fi
    sleep 1
  done
  [ "$ready" = 1 ] || { echo "server never answered"; return 1; }
  cat "$OUT/plan-$name.txt"
  "$BIN" loadtest --addr "http://127.0.0.1:$grpc" \
    --metrics-url "http://127.0.0.1:$metrics/metrics" --concurrency 1,8 \
    --duration-s "$LOADTEST_S" --warmup-s 2 --request-limit-s 120 --scenes 16 \
    --json-out "$OUT/loadtest-$name.json" --no-progress || rc=$?
  return "$rc"
)

for m in "${MODELS[@]}"; do
  dir="$OUT/models/$m"
  [ -f "$dir/model.safetensors" ] || continue
  mem_watch_start "$OUT/mem-bench-$m.txt"
  step "bench-$m" "$HELPER" plan-bench --model "$dir" --device "$DEVICE" --dtype "$DTYPE" \
    --sizes 1,8 --reps "$REPS" --json-out "$OUT/bench-$m.json"
  mem_watch_stop
  mem_watch_start "$OUT/mem-loadtest-$m.txt"
  step "loadtest-$m" serve_and_load "$dir" "$m"
  mem_watch_stop
done

# ---- summary --------------------------------------------------------------------------------
step summary python3 tools/gpu/summary.py "$OUT"
cat "$OUT/summary.md" 2>/dev/null
echo
echo "summary: $OUT/summary.json, $OUT/summary.md ($failures failed step(s))"
[ "$failures" -eq 0 ]
