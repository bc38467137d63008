#!/usr/bin/env bash
# Makes, on a fresh development machine, the ignored folders a two-call GPU lease carries
# (benchmarks/device/README.md): .gpuwhl_min (pure-Python / cp312 wheels the GPU machine lacks),
# .annyslim (anny without the data files its compact cache replaces), .gpu (motion bank, compact
# anny cache, packed train characters) and .gpuz (.gpu gzipped). Warp itself: ../shared/device/pack-warp.sh.
# Usage, from the checkout's root: SFPT_SHARED_DIR=../shared bash benchmarks/device/pack_carry.sh
set -euo pipefail
: "${SFPT_SHARED_DIR:?set SFPT_SHARED_DIR to the shared data folder}"
mkdir -p .git/info && touch .git/info/exclude
for p in /.gpu/ /.gpuz/ /.gpuwhl_min/ /.annyslim/ /.bench_old/ /runs/ /out/; do
  grep -qxF "$p" .git/info/exclude || echo "$p" >> .git/info/exclude
done
if [ ! -d .gpuwhl_min ]; then  # the GPU machine runs CPython 3.12 on x86_64
  # fast-simplification: the newest release with a manylinux2014 wheel (0.1.12 on 2026-12-17; 0.2.0
  # needs glibc 2.28) - its simplify(points, triangles, target_count=) is the call decimate.py makes
  python3 -m pip download -q --no-deps -d .gpuwhl_min trimesh roma tqdm
  python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 \
    --platform manylinux2014_x86_64 --platform manylinux_2_17_x86_64 -d .gpuwhl_min fast-simplification
fi
if [ ! -f .annyslim/anny-slim.tar.gz ]; then
  anny_dir=$(python3 -c 'import anny, os; print(os.path.dirname(anny.__file__))')
  parent=$(dirname "$anny_dir")
  keep='data/mpfb2/rigs/standard/(rig|weights)\.cmu_mb\.json$'  # the upright test's rig (session 9)
  list=$(mktemp)
  (cd "$parent" && find anny -type f ! -name '*.pyc' -print | while read -r f; do
     size=$(stat -c %s "$f")
     if [ "$size" -le 20480 ] || [[ "$f" == *.py ]] || [[ "$f" =~ $keep ]]; then echo "$f"; fi  # every module: some grew past 20 kB (anny 0.6.2)
   done) > "$list"
  mkdir -p .annyslim
  tar czf .annyslim/anny-slim.tar.gz -C "$parent" -T "$list" \
    "$(cd "$parent" && ls -d anny-*.dist-info)"
  rm -f "$list"
fi
if [ ! -f .gpu/motion_bank.safetensors ]; then
  python3 benchmarks/build_motion_bank.py --out .gpu/motion_bank.safetensors --anny-cache-out .gpu/anny_cache
fi
if [ ! -f .gpu/characters_train.safetensors ]; then
  python3 -m sfpt_warp.data.sources --pack-characters .gpu/characters_train.safetensors --split train
fi
mkdir -p .gpuz && tar czf .gpuz/gpu.tar.gz -C .gpu .
# the slim anny must build a body from the compact cache on its own, as the GPU machine will
# (session 28: a module over the size limit was left out, and the lease's first training call failed)
check=$(mktemp -d)
tar xzf .annyslim/anny-slim.tar.gz -C "$check"
PYTHONPATH="$check:$PWD" ANNY_CACHE_DIR=.gpu/anny_cache SFPT_ANNY_SKINNING=lbs python3 -c "
import anny, sys
assert anny.__file__.startswith(sys.argv[1]), anny.__file__
from sfpt_warp.data.anny_bodies import load_anny
load_anny()" "$check" || { echo "pack_carry.sh: the slim anny in .annyslim cannot build a body (see above)" >&2; rm -rf "$check"; exit 1; }
rm -rf "$check"
du -sh .gpuwhl_min .annyslim .gpuz .gpu
