#!/usr/bin/env bash
# On the GPU machine: install Warp + wheels, run the kernel tests on CUDA, then the kernel benchmark.
set -uo pipefail
source .device/warp-b/install.sh
python3 -m pip install -q --no-index --no-deps --no-compile --target /tmp/site .gpuwhl/*.whl
ln -sfn "$PWD/kernels" /tmp/site/sfpt_kernels  # the kernels/ directory is imported as sfpt_kernels
export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1 SFPT_TEST_DEVICES=cuda
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv
python3 -c "import torch, warp; print('torch', torch.__version__, 'warp', warp.__version__, torch.cuda.get_device_name())"
mkdir -p "${OUT:-device_out}"
timeout 200 python3 -m pytest -q -p no:cacheprovider tests/test_bridge.py tests/test_kernels_centroids.py \
  tests/test_kernels_skinning.py tests/test_kernels_edges.py tests/test_kernels_procrustes.py -k cuda 2>&1 | tail -15 | tee "${OUT:-device_out}/cuda_tests.txt"
timeout 300 python3 benchmarks/bench_kernels.py --device cuda --reps 20 --out "${OUT:-device_out}/kernels_cuda.md" 2>&1 | grep -v "^Module"
