#!/usr/bin/env bash
# On the GPU machine (after lease.sh): time the training step
# at several batch sizes and precisions. Usage: bash benchmarks/device/train_step.sh [CONFIG]
set -uo pipefail
config=${1:-configs/train_gpu_finetune.json}
source benchmarks/device/paths.sh || exit 1
sfpt_data_env
mkdir -p "${OUT:-device_out}"
python3 benchmarks/bench_train_step.py --config "$config" --batch-sizes "${BATCHES:-16,32,64}" \
  --precisions "${PRECISIONS:-fp32,bf16}" --steps 6 --warmup 2 --n-batches 2 --out "${OUT:-device_out}/train_step.md" 2>&1 | grep -v "^Module"
