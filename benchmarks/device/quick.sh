#!/usr/bin/env bash
# A short lease's second call (after `bash .device/warp-a/stage.sh`), carrying .device/warp-b,
# .gpuwhl_min, .annyslim and .gpuz like lease.sh, for when little device time is left: installs,
# runs the CUDA tests of the newest kernels and ops only (segment_max, relu_batchnorm, heading,
# source fit, the inference path with bfloat16 messages, piece smoothing, rotation skinning), one transfer benchmark, then (MINUTES > 0) the training throughput run.
# Usage: bash benchmarks/device/quick.sh [MINUTES]
set -uo pipefail
minutes=${1:-0}
source benchmarks/device/paths.sh || exit 1
sfpt_lease_setup  # wheels, anny, data, CUDA-only tests, $out (paths.sh)
timeout 120 python3 -m pytest -q -p no:cacheprovider tests/test_kernels_segment_max.py tests/test_kernels_relu_batchnorm.py \
  tests/test_heading.py tests/test_source_fit.py tests/test_model_inference.py tests/test_piece_smoothing.py tests/test_rotation_skinning.py -k cuda --tb=short 2>&1 | grep -v '^Module' > "$out/cuda_tests_quick_full.txt"
grep -E "^E |FAILED|passed|failed" "$out/cuda_tests_quick_full.txt" | cut -c1-300 | tail -30 | tee "$out/cuda_tests_quick.txt"
timeout 100 python3 benchmarks/bench_transfer.py --device cuda --reps 5 --pyprofile 25 2>&1 \
  | grep -v "^Module" | tee "$out/transfer_cuda.txt"
timeout 60 python3 benchmarks/bench_transfer.py --device cuda --reps 5 --precision float32,bfloat16 2>&1 \
  | grep -v "^Module" | tee "$out/transfer_cuda_precisions.txt"
if [ "$minutes" != 0 ]; then
  STEP_BENCH=0 bash benchmarks/device/throughput.sh "$minutes"
fi
