#!/usr/bin/env bash
# On the GPU machine (after kernels.sh and install_anny.sh, carrying .gpu): a short training-step
# benchmark (batch 32 / 64, fp32 / bf16), then training for MINUTES. Usage: ... MINUTES [CONFIG]
set -uo pipefail
BATCHES=${BATCHES:-32,64} PRECISIONS=${PRECISIONS:-fp32,bf16} timeout ${PROBE_S:-120} \
  bash benchmarks/device/train_step.sh "${2:-configs/train_gpu_finetune.json}"
bash benchmarks/device/train.sh "${1:-7}" "${2:-configs/train_gpu_finetune.json}"
