#!/usr/bin/env bash
# A later call of a lease (after quick.sh or lease.sh on the same warm machine; carries nothing): every
# test file's CUDA cases, then the heading estimate per device. Writes cuda_tests_all.txt and
# heading.txt to $OUT. Usage: bash benchmarks/device/cuda_tests.sh
set -uo pipefail
source benchmarks/device/paths.sh || exit 1
export SFPT_TEST_DEVICES=cuda
sfpt_data_env
out=${OUT:-device_out}
mkdir -p "$out"
timeout 150 python3 -m pytest -q -p no:cacheprovider tests -k cuda --tb=short 2>&1 | grep -v '^Module' > "$out/cuda_tests_all.txt"
tail -25 "$out/cuda_tests_all.txt"
timeout 80 python3 benchmarks/bench_heading.py --reps 20 2>&1 | grep -v '^Module' | tee "$out/heading.txt"
