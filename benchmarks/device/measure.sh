#!/usr/bin/env bash
# The second call of a short GPU lease (after `bash .device/warp-a/stage.sh`), carrying .device/warp-b
# and .gpuwhl_min only: the product's timings on CUDA, no training. One transfer onto a 5k-vertex
# target (+ 300 refinement steps), then the kernel benchmark's target points (BENCH_S seconds).
set -uo pipefail
source benchmarks/device/paths.sh || exit 1
sfpt_install .gpuwhl_min
out=${OUT:-device_out}
mkdir -p "$out"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee "$out/gpu.txt"
SFPT_TEST_DEVICES=cuda timeout 90 python3 -m pytest -q -p no:cacheprovider tests/test_refine.py 2>&1 | tail -4 | tee "$out/refine_tests.txt"
SFPT_TEST_DEVICES=cuda timeout 60 python3 -m pytest -q -p no:cacheprovider tests/test_source_fit.py -k cuda 2>&1 | tail -2 | tee "$out/source_fit_tests.txt"
timeout 150 python3 benchmarks/bench_transfer.py --device cuda --reps 10 --refine --refine-steps 300 2>&1 \
  | grep -v "^Module" | tee "$out/transfer_cuda_refine.txt"
timeout 90 python3 benchmarks/bench_transfer.py --device cuda --reps 10 2>&1 | grep -v "^Module" | tee "$out/transfer_cuda.txt"
timeout "${BENCH_S:-150}" python3 benchmarks/bench_kernels.py --device cuda --reps 10 --grid "${GRID:-1:5000,64:5000,256:20000}" \
  --out "$out/kernels_cuda.md" 2>&1 | grep -v "^Module"
