#!/usr/bin/env bash
# On the GPU machine: train for MINUTES (resuming the run folder kept on that machine), then copy
# the small files of the run to $OUT. Usage: [RUN_NAME=name] [SEED=n] bash benchmarks/device/train.sh MINUTES [CONFIG]
set -uo pipefail
minutes=${1:-8}
config=${2:-configs/train_gpu_finetune.json}
source benchmarks/device/paths.sh || exit 1
sfpt_data_env
run="$(python3 -c 'import tempfile; print(tempfile.gettempdir())')/${RUN_NAME:-sfpt_run}"  # survives between calls on a warm machine; RUN_NAME=x: another run
if [ -d .resume ] && [ ! -f "$run/last.json" ]; then  # a fresh machine: continue a run from carried checkpoint files
  mkdir -p "$run" && cp .resume/* "$run"/
fi
python3 -m sfpt_warp.train --config "$config" ${SEED:+--seed "$SEED"} --out "$run" --max-minutes "$minutes" 2>&1 \
  | tr '\r' '\n' | grep -v "^Module" | awk 'NR % 20 == 1 || /sfpt|Error|error|Traceback/' | tail -60
out=${OUT:-device_out}
mkdir -p "$out"
cp "$run"/best.safetensors "$run"/last.safetensors "$run"/last.json "$run"/metrics.jsonl "$run"/curves.png "$run"/config.json "$out"/ 2>/dev/null
python3 - "$run" <<'PY'
import json, sys
rows = [json.loads(l) for l in open(sys.argv[1] + "/metrics.jsonl")]
tr = [r for r in rows if r["kind"] == "train"]
va = [r for r in rows if r["kind"] == "val"]
if tr:
    sps = sorted(r["samples_per_s"] for r in tr[-20:])
    waits = sorted(r.get("data_wait", float("nan")) for r in tr[-20:])
    print("steps", tr[-1]["step"], "samples", tr[-1]["samples"], "median samples/s (last 20 logs)", sps[len(sps) // 2],
          "median data wait", waits[len(waits) // 2])
for r in va[-5:]:
    print("val", r["step"], r["pmd"])
PY
