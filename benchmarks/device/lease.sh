#!/usr/bin/env bash
# The second call of a GPU lease (after `bash .device/warp-a/stage.sh`), carrying .device/warp-b,
# .gpuwhl_min (trimesh, roma, tqdm, fast-simplification wheels), .annyslim (anny without the data
# files its compact cache replaces) and .gpuz (motion bank + anny cache + train characters, gzipped):
# installs everything in the machine's temp dir (kept on a warm machine: benchmarks/device/paths.sh),
# runs the CUDA tests, the source-fit benchmark and (BENCH_TRANSFER=1, default) the transfer benchmark, then trains MINUTES (with CONFIG, default train.sh's).
# Usage: [CUDA_TESTS=0] [BENCH_TRANSFER=0] [BENCH_REFINE=0] bash benchmarks/device/lease.sh MINUTES [CONFIG]   (MINUTES=0: no training)
# Later calls on the same machine need no carried files: `bash benchmarks/device/train.sh MINUTES`.
set -uo pipefail
minutes=${1:-7}
source benchmarks/device/paths.sh || exit 1
sfpt_lease_setup  # wheels, anny, data, CUDA-only tests, $out (paths.sh)
if [ "${CUDA_TESTS:-1}" = 1 ]; then  # CUDA_TESTS=0: skip the CUDA tests and the graph check (a short lease)
timeout 100 python3 -m pytest -q -p no:cacheprovider tests/test_bridge.py tests/test_batch.py tests/test_kernels_centroids.py \
  tests/test_kernels_skinning.py tests/test_kernels_edges.py tests/test_kernels_procrustes.py tests/test_kernels_segment_max.py tests/test_kernels_relu_batchnorm.py tests/test_mesh_closest.py tests/test_refine.py tests/test_source_fit.py tests/test_cycle.py tests/test_upright.py tests/test_model.py tests/test_model_inference.py tests/test_mirror.py tests/test_heading.py \
  -k cuda --tb=short 2>&1 | grep -v '^Module' > "$out/cuda_tests_full.txt"
grep -E "^E |FAILED|passed|failed" "$out/cuda_tests_full.txt" | cut -c1-300 | tail -40 | tee "$out/cuda_tests.txt"
timeout 120 python3 benchmarks/device/refine_graph_check.py 2>&1 | grep -v "^Module" | tail -14 | tee "$out/refine_graph.txt"
fi
timeout 60 python3 benchmarks/bench_source_fit.py --device cuda 2>&1 | grep -v "^Module" | tee "$out/source_fit_cuda.txt"
if [ "${BENCH_TRANSFER:-1}" = 1 ]; then  # one transfer on CUDA, then with refinement (+ 300 steps): docs/benchmarks.md
  timeout 100 python3 benchmarks/bench_transfer.py --device cuda --reps 5 --profile 15 --pyprofile 30 2>&1 \
    | grep -v "^Module" | tee "$out/transfer_cuda.txt"
  timeout 60 python3 benchmarks/bench_transfer.py --device cuda --reps 5 --mirror 2>&1 \
    | grep -v "^Module" | grep -E "^## |median|prepare" | tee "$out/transfer_cuda_mirror.txt"
  if [ "${BENCH_REFINE:-1}" = 1 ]; then  # BENCH_REFINE=0: not the run with refinement
  timeout 100 python3 benchmarks/bench_transfer.py --device cuda --reps 3 --refine --refine-steps 300 2>&1 \
    | grep -v "^Module" | tee "$out/transfer_cuda_refine.txt"
  fi
fi
if [ "$minutes" != 0 ]; then  # 0: install, test and time only
  GPU_DATA=$gpu_data bash benchmarks/device/train.sh "$minutes" ${2:-}
fi
