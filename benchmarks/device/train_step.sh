#!/usr/bin/env bash
# On the GPU machine (after kernels.sh and install_anny.sh, carrying .gpu): time the training step
# at several batch sizes and precisions. Usage: bash benchmarks/device/train_step.sh [CONFIG]
set -uo pipefail
config=${1:-configs/train_gpu_finetune.json}
source .device/warp-b/install.sh >/dev/null 2>&1 || true
export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1
data=${GPU_DATA:-$PWD/.gpu}
[ -d "$data" ] || data=/tmp/gpu
export ANNY_CACHE_DIR=$data/anny_cache SFPT_MOTION_BANK=$data/motion_bank.safetensors \
       SFPT_CHARACTERS_PACK=$data/characters_train.safetensors SFPT_ANNY_SKINNING=lbs
mkdir -p "${OUT:-device_out}"
python3 benchmarks/bench_train_step.py --config "$config" --batch-sizes "${BATCHES:-16,32,64}" \
  --precisions "${PRECISIONS:-fp32,bf16}" --steps 6 --warmup 2 --n-batches 2 --out "${OUT:-device_out}/train_step.md" 2>&1 | grep -v "^Module"
