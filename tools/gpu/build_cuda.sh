#!/usr/bin/env bash
# Builds the CUDA `strata` binary on a machine without a GPU (README.md, section GPU)
# and packs it for the GPU machine, which has no Rust toolchain and gets only a small working tree:
#   .gpu/strata.xz      the stripped binary (~61 MiB), xz-compressed (~8 MB)
#   .gpu/run_on_gpu.sh  finds the image's CUDA 13 libraries and runs it
# Then on the device (carry ".gpu"): bash tools/gpu/device_checks.sh
#
# Environment: CUDA_VENV (toolkit venv, default $TMPDIR/cu13), CUDA_COMPUTE_CAP (default 90 =
# H100/H200), NICE (default 10), CUDAFORGE_THREADS (nvcc jobs, default 2).
set -euo pipefail
cd "$(dirname "$0")/../.."
here=tools/gpu
export CUDA_VENV=${CUDA_VENV:-${TMPDIR:-/tmp}/cu13}

# cudarc's sources must be in the registry before the stub libcuda.so can be generated from them.
cargo fetch --quiet

# The toolkit (nvcc, headers, link libs + libcuda stub) from PyPI, installed once per CUDA_VENV.
stub=$(ls "$CUDA_VENV"/lib/python3*/site-packages/nvidia/cu13/lib/stubs/libcuda.so 2>/dev/null | head -1 || true)
if [[ -z $stub ]]; then
  setup=$here/setup_cuda13_pip.sh
  eval "$(bash "$setup" | tail -1)"
else
  cu=${stub%/lib/stubs/libcuda.so}
  export CUDA_HOME=$cu PATH=$cu/bin:$PATH
fi
export CUDA_COMPUTE_CAP=${CUDA_COMPUTE_CAP:-90}
export CUDAFORGE_THREADS=${CUDAFORGE_THREADS:-2}
echo "CUDA_HOME=$CUDA_HOME CUDA_COMPUTE_CAP=$CUDA_COMPUTE_CAP ($(nvcc --version | tail -1))"

start=$(date +%s)
# Without the optional `video` feature (FFmpeg's libraries, which the GPU image lacks and the binary
# would need to start at all): AV1 mp4 datasets (LeRobot's default) still decode there through the
# built-in rav1d decoder, as do datasets with images in parquet.
nice -n "${NICE:-10}" cargo build --release --no-default-features --features cuda --target-dir target/cuda -p strata-cli
echo "build: $(( $(date +%s) - start )) s"

bin=target/cuda/release/strata
mkdir -p .gpu
strip -o .gpu/strata "$bin"
xz -T2 -6 -f .gpu/strata          # -> .gpu/strata.xz (the uncompressed copy would not fit the carry limit)
install -m 755 $here/run_on_gpu.sh .gpu/run_on_gpu.sh
file "$bin"
echo "libraries (libcuda.so.1 is the GPU machine's driver; here only a link-time stub exists):"
ldd "$bin" | grep -E 'cu|nvrtc|not found' || true
ls -l "$bin" .gpu/
