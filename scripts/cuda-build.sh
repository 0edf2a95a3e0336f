#!/usr/bin/env bash
# Builds `fare` with candle's CUDA backend on a machine without CUDA or a GPU:
#
#   scripts/cuda-build.sh [cargo build arguments]   # default: --release -p fare-cli
#
# 1. installs scripts/cuda-requirements.txt (nvcc, headers, cuBLAS, cuRAND, NVRTC of CUDA
#    13.0, from PyPI) into the ignored .cuda/;
# 2. gives that folder the layout cudarc's build script searches (unversioned library names
#    in lib/) and a link-time stub of the driver library in lib/stubs/: libcuda.so with
#    SONAME libcuda.so.1 and every driver function cudarc declares, each returning
#    CUDA_ERROR_UNKNOWN. It only satisfies the linker (NVIDIA's toolkit ships the same kind
#    of stub); at run time the GPU machine's own libcuda.so.1 is loaded instead;
# 3. runs `cargo build --features cuda` into target/cuda/ (kept apart from the CPU build).
#
# The binary needs, on the GPU machine, the driver (libcuda.so.1) and libcublas.so.13,
# libcublasLt.so.13, libcudart.so.13, libcurand.so.10 and libnvrtc.so.13 on LD_LIBRARY_PATH
# (PyTorch's cu13 wheels ship them: scripts/gpu-check.sh finds them). CUDA_COMPUTE_CAP
# (default 90: H100/H200) picks the architecture candle's kernels are compiled for.
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$PWD/.cuda
PY=${PYTHON:-python3}
if [ ! -x "$ROOT/venv/bin/pip" ]; then "$PY" -m venv "$ROOT/venv"; fi
if ! cmp -s scripts/cuda-requirements.txt "$ROOT/installed.txt" 2>/dev/null; then
  rm -rf "$ROOT/py"
  "$ROOT/venv/bin/pip" install -q --target "$ROOT/py" -r scripts/cuda-requirements.txt
  cp scripts/cuda-requirements.txt "$ROOT/installed.txt"
fi
CUDA=$ROOT/py/nvidia/cu13
for lib in cublas cublasLt cudart curand nvrtc; do
  real=$(cd "$CUDA/lib" && ls lib$lib.so.* | grep -v builtins | head -1)
  ln -sfn "$real" "$CUDA/lib/lib$lib.so"
done
mkdir -p "$CUDA/lib/stubs"
if [ ! -f "$CUDA/lib/stubs/libcuda.so" ]; then
  ver=$(awk '/^name = "cudarc"$/ {getline; gsub(/"/, "", $3); print $3}' Cargo.lock)
  find_sys() { ls "${CARGO_HOME:-$HOME/.cargo}"/registry/src/*/cudarc-"$ver"/src/driver/sys/mod.rs 2>/dev/null | head -1 || true; }
  sys=$(find_sys)
  if [ -z "$sys" ]; then cargo fetch --locked; sys=$(find_sys); fi
  [ -n "$sys" ] || { echo "cuda-build: cudarc $ver's sources not found" >&2; exit 1; }
  grep -oE '^pub unsafe fn cu[A-Za-z0-9_]+' "$sys" | sed 's/^pub unsafe fn //' | sort -u \
    | awk '{print "int " $1 "(void) { return 999; }"}' > "$CUDA/lib/stubs/libcuda_stub.c"
  gcc -shared -fPIC -Wl,-soname,libcuda.so.1 -o "$CUDA/lib/stubs/libcuda.so" "$CUDA/lib/stubs/libcuda_stub.c"
fi
export PATH=$CUDA/bin:$PATH CUDA_ROOT=$CUDA CUDA_PATH=$CUDA
export CUDA_COMPUTE_CAP=${CUDA_COMPUTE_CAP:-90}
export CARGO_TARGET_DIR=${CARGO_TARGET_DIR:-$PWD/target/cuda}
nvcc --version | tail -1
if [ $# -eq 0 ]; then set -- --release -p fare-cli; fi
cargo build --locked --features cuda "$@"
