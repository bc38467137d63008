#!/usr/bin/env bash
# On the GPU machine (after lease.sh or measure.sh + the data): the throughput target of issue 4 at
# ~2.5k vertices (configs/throughput_2k5.json: every mesh subdivided and decimated to 5k faces).
# 1. a real training run of the full network (data workers included) for MINUTES in a scratch folder,
#    median samples/s over the logged windows after the workers' start-up;
# 2. the training step alone on pre-built batches (bench_train_step.py), fp32 + TF32 and bf16.
# Usage: [STEP_BENCH=0] [CONFIG=...] bash benchmarks/device/throughput.sh [MINUTES]   (STEP_BENCH=0: part 1 only)
set -uo pipefail
minutes=${1:-3}
config=${CONFIG:-configs/throughput_2k5.json}  # CONFIG=configs/throughput_2k5_bf16.json: the same in bf16
source benchmarks/device/paths.sh || exit 1
sfpt_data_env
out=${OUT:-device_out}
mkdir -p "$out"
run="$(python3 -c 'import tempfile; print(tempfile.gettempdir())')/sfpt_throughput"
rm -rf "$run"
timeout $((minutes * 60 + 120)) python3 -m sfpt_warp.train --config "$config" --out "$run" --max-minutes "$minutes" 2>&1 \
  | tr '\r' '\n' | grep -E "sfpt|Error|error|Traceback" | tail -8
tag=$(basename "$config" .json)  # throughput_2k5 / throughput_2k5_bf16: one pair of files per config
cp "$run"/metrics.jsonl "$out/${tag}_metrics.jsonl" 2>/dev/null
python3 - "$run/metrics.jsonl" <<'PY' | tee "$out/${tag}.txt"
import json, statistics, sys
rows = [json.loads(l) for l in open(sys.argv[1]) if '"train"' in l]
rows = [r for r in rows if r.get("kind") == "train"][2:]  # skip the windows of the workers' start-up
if rows:
    sps = [r["samples_per_s"] for r in rows]
    wait = statistics.median(r.get("data_wait", float("nan")) for r in rows)
    print(f"full training, {len(rows)} windows after start-up: median {statistics.median(sps):.1f} samples/s "
          f"(min {min(sps):.1f}, max {max(sps):.1f}), waiting for data {100 * wait:.0f} % of the time, "
          f"last step {rows[-1]['step']}")
PY
[ "${STEP_BENCH:-1}" = 0 ] && exit 0
timeout 240 python3 benchmarks/bench_train_step.py --config "$config" --batch-sizes "${BATCHES:-32,64}" \
  --precisions "${PRECISIONS:-fp32,bf16}" --steps 6 --warmup 2 --n-batches 2 --out "$out/train_step_2k5.md" 2>&1 | grep -v "^Module"
