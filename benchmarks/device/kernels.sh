#!/usr/bin/env bash
# On the GPU machine: install Warp + wheels, run the kernel tests on CUDA, the kernel benchmark on a
# reduced grid (the target points), then one pose transfer (+ refinement) on CUDA.
set -uo pipefail
source benchmarks/device/paths.sh || exit 1
sfpt_install .gpuwhl
export SFPT_TEST_DEVICES=cuda
out=${OUT:-device_out}
mkdir -p "$out"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv
python3 -c "import torch, warp; print('torch', torch.__version__, 'warp', warp.__version__, torch.cuda.get_device_name())"
[ "${SKIP_TESTS:-0}" = 1 ] || timeout 150 python3 -m pytest -q -p no:cacheprovider tests/test_bridge.py tests/test_kernels_centroids.py \
  tests/test_kernels_skinning.py tests/test_kernels_edges.py tests/test_kernels_procrustes.py tests/test_mesh_closest.py -k cuda 2>&1 | tail -15 | tee "$out/cuda_tests.txt"
timeout ${BENCH_S:-240} python3 benchmarks/bench_kernels.py --device cuda --reps 10 --grid ${GRID:-1:5000,16:5000,64:5000,256:20000} \
  --out "$out/kernels_cuda.md" 2>&1 | grep -v "^Module"
timeout 90 python3 benchmarks/bench_transfer.py --device cuda --reps 5 2>&1 | grep -v "^Module" | tee "$out/transfer_cuda.txt"
timeout 90 python3 benchmarks/bench_transfer.py --device cuda --reps 5 --refine --refine-steps 300 2>&1 | grep -v "^Module" | tee -a "$out/transfer_cuda.txt"
