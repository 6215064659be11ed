#!/usr/bin/env bash
# Builds bevvlm with the `cuda` feature on a machine with no GPU and no system CUDA toolkit.
#
#   tools/cuda/build.sh            # toolkit + `cargo build --release --features cuda` + clippy
#   tools/cuda/build.sh env        # toolkit only; prints the exports (eval "$(... env)")
#   tools/cuda/build.sh build      # toolkit + build + linkage check
#   tools/cuda/build.sh clippy     # toolkit + clippy
#
# The CUDA toolkit comes from PyPI wheels (tools/cuda/requirements.txt: nvcc, cicc, headers,
# libcudart, NVRTC, cuRAND, cuBLAS) installed into a virtualenv; nothing else is downloaded.
# candle 0.11.1 links its CUDA libraries at build time (cudarc's `dynamic-linking`): the
# toolkit libraries come from the wheels, and the one library no wheel ships, the driver's
# libcuda.so, is a link-time stub generated here from cudarc's own list of driver entry points
# (as the toolkit's lib/stubs/libcuda.so is). The stub is only on the link path: at run time
# the real libcuda.so.1 of the NVIDIA driver is loaded (see the linkage check below).
#
# Environment:
#   BEVVLM_CUDA_VENV   virtualenv for the wheels (default ~/.cache/bevvlm/cuda-venv)
#   CUDA_COMPUTE_CAP   GPU architecture of the kernels (default 80). candle's build takes one
#                      value. 80 emits compute_80 PTX, which the driver JIT-compiles for sm_80
#                      (A100), sm_86/89 (A10, L4) and sm_90 (H100); 90 would emit sm_90a code,
#                      which runs on H100/H200 only.
#   CARGO_TARGET_DIR   default target/cuda (kept apart from the CPU build's target/). CI uses
#                      target/ itself: only candle and bevvlm are compiled again (the CUDA
#                      binary then replaces the CPU one in target/release).
#   CUDAFORGE_THREADS  parallel nvcc jobs of candle's kernel build (default: all cores)
set -euo pipefail

ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)
cd "$ROOT"
REQ=tools/cuda/requirements.txt
VENV=${BEVVLM_CUDA_VENV:-${XDG_CACHE_HOME:-$HOME/.cache}/bevvlm/cuda-venv}
export CUDA_COMPUTE_CAP=${CUDA_COMPUTE_CAP:-80}
export CARGO_TARGET_DIR=${CARGO_TARGET_DIR:-target/cuda}
export CARGO_TERM_COLOR=${CARGO_TERM_COLOR:-never}
# candle-kernels' nvcc runs (cudaforge) use half the cores by default, one on a 2-core machine;
# most of the CUDA build is nvcc on its quantized / MoE kernels, so use them all.
export CUDAFORGE_THREADS=${CUDAFORGE_THREADS:-$(nproc)}

what=${1:-all}
case $what in all | env | build | clippy) ;; *)
  echo "usage: $0 [all|env|build|clippy]" >&2
  exit 2
  ;;
esac

log() { if [ "$what" = env ]; then echo "$*" >&2; else echo "$*"; fi; }
now() { date +%s; }

# ---- toolkit -------------------------------------------------------------------------------
t0=$(now)
have_pinned() {
  [ -x "$VENV/bin/python" ] && "$VENV/bin/python" - "$REQ" <<'PY' 2>/dev/null
import re, sys
from importlib.metadata import version
for line in open(sys.argv[1]):
    line = line.split("#")[0].strip()
    if not line:
        continue
    name, want = re.split(r"==", line)
    if version(name) != want:
        sys.exit(1)
PY
}
if ! have_pinned; then
  log "installing the CUDA toolkit wheels ($REQ) into $VENV"
  python3 -m venv "$VENV"
  "$VENV/bin/python" -m pip install --quiet --disable-pip-version-check \
    --only-binary :all: --no-deps -r "$REQ"
fi
CUDA_ROOT=$("$VENV/bin/python" -c 'import nvidia, os; print(os.path.join(list(nvidia.__path__)[0], "cu13"))')
[ -x "$CUDA_ROOT/bin/nvcc" ] || { echo "no nvcc in $CUDA_ROOT/bin" >&2; exit 1; }

# Unversioned names for the linker (the wheels ship only the SONAME files).
for lib in cudart.so.13 cublas.so.13 cublasLt.so.13 curand.so.10 nvrtc.so.13; do
  ln -sfn "lib$lib" "$CUDA_ROOT/lib/lib${lib%.so.*}.so"
done

# The driver stub: every cu* entry point cudarc 0.19 may call, as an empty function, in a
# shared object named like the driver (SONAME libcuda.so.1). Regenerated when cudarc changes.
CUDARC_VERSION=$(awk '/^name = "cudarc"$/ { getline; gsub(/[^0-9.]/, ""); print; exit }' Cargo.lock)
CUDARC_SRC=""
for d in "${CARGO_HOME:-$HOME/.cargo}"/registry/src/*/cudarc-"$CUDARC_VERSION"; do
  [ -f "$d/src/driver/sys/mod.rs" ] && CUDARC_SRC=$d
done
if [ -z "$CUDARC_SRC" ]; then
  log "fetching crates (cudarc $CUDARC_VERSION source is needed for the driver stub)"
  cargo fetch --locked >&2
  for d in "${CARGO_HOME:-$HOME/.cargo}"/registry/src/*/cudarc-"$CUDARC_VERSION"; do
    [ -f "$d/src/driver/sys/mod.rs" ] && CUDARC_SRC=$d
  done
fi
[ -n "$CUDARC_SRC" ] || { echo "cudarc $CUDARC_VERSION source not found" >&2; exit 1; }
STUBS=$CUDA_ROOT/lib/stubs
mkdir -p "$STUBS"
stamp="$STUBS/.cudarc-$CUDARC_VERSION"
if [ ! -f "$stamp" ] || [ ! -f "$STUBS/libcuda.so" ]; then
  grep -oE '^pub unsafe fn cu[A-Za-z0-9_]+' "$CUDARC_SRC/src/driver/sys/mod.rs" |
    sed 's/^pub unsafe fn //' | sort -u |
    awk '{ printf "void %s(void) {}\n", $1 }' >"$STUBS/libcuda-stub.c"
  cc -shared -fPIC -O0 -Wl,-soname,libcuda.so.1 -o "$STUBS/libcuda.so" "$STUBS/libcuda-stub.c"
  ln -sfn libcuda.so "$STUBS/libcuda.so.1"
  rm -f "$STUBS"/.cudarc-*
  touch "$stamp"
fi

# CUDA_ROOT also gives the linker `-rpath-link` to the wheels' libraries (they need each
# other: libcublas -> libcublasLt), from build.rs rather than RUSTFLAGS, so that a CUDA build
# in the CPU build's target directory (CARGO_TARGET_DIR=target, as CI does) recompiles only
# candle and bevvlm: RUSTFLAGS is part of every crate's fingerprint.
export CUDA_ROOT
export PATH="$CUDA_ROOT/bin:$PATH"
if [ "$what" = env ]; then
  printf 'export CUDA_ROOT=%q CUDA_COMPUTE_CAP=%q CARGO_TARGET_DIR=%q PATH=%q CUDAFORGE_THREADS=%q\n' \
    "$CUDA_ROOT" "$CUDA_COMPUTE_CAP" "$CARGO_TARGET_DIR" "$PATH" "$CUDAFORGE_THREADS"
  exit 0
fi
log "toolkit: $("$CUDA_ROOT/bin/nvcc" --version | sed -n 4p) at $CUDA_ROOT ($(($(now) - t0)) s)"
log "CUDA_COMPUTE_CAP=$CUDA_COMPUTE_CAP CARGO_TARGET_DIR=$CARGO_TARGET_DIR"

# ---- build ---------------------------------------------------------------------------------
linkage_check() {
  local bin=$CARGO_TARGET_DIR/release/bevvlm
  log "linkage of $bin:"
  readelf -d "$bin" | grep -E 'NEEDED|RPATH|RUNPATH' | sed 's/^/      /'
  local needed
  needed=$(readelf -d "$bin" | sed -n 's/.*(NEEDED).*\[\(.*\)\]/\1/p')
  # The driver is a plain NEEDED entry (its SONAME, from the stub); the toolkit libraries the
  # binary uses are too (the linker's --as-needed drops any it does not call).
  grep -qx libcuda.so.1 <<<"$needed" || { echo "FAIL  $bin does not need libcuda.so.1" >&2; return 1; }
  if grep -q stubs <<<"$needed"; then echo "FAIL  $bin needs a stub path" >&2; return 1; fi
  if readelf -d "$bin" | grep -qE 'RPATH|RUNPATH'; then
    echo "FAIL  $bin carries an RPATH/RUNPATH (the build's stub must not be found at run time)" >&2
    return 1
  fi
  # The kernels were compiled for the requested architecture (PTX is embedded as text).
  if ! grep -aq "^\.target sm_${CUDA_COMPUTE_CAP}" "$bin"; then
    echo "FAIL  no '.target sm_${CUDA_COMPUTE_CAP}' PTX in $bin" >&2
    return 1
  fi
  log "      ok: driver and toolkit libraries are dynamic NEEDED entries, no RPATH; PTX for sm_${CUDA_COMPUTE_CAP}"
  log "      run time needs: the NVIDIA driver's libcuda.so.1 (CUDA 13: r580+) and the other NEEDED"
  log "      CUDA libraries above on the loader path (e.g. LD_LIBRARY_PATH=$CUDA_ROOT/lib)"
}

if [ "$what" = all ] || [ "$what" = build ]; then
  t=$(now)
  cargo build --release --locked --features cuda
  log "cuda release build: $(($(now) - t)) s"
  linkage_check
fi
if [ "$what" = all ] || [ "$what" = clippy ]; then
  t=$(now)
  # --release shares the build scripts' output (candle's nvcc run) with the build above.
  cargo clippy --release --locked --features cuda --all-targets -- -D warnings
  log "cuda clippy: $(($(now) - t)) s"
fi
log "tools/cuda/build.sh $what: $(($(now) - t0)) s in all"
