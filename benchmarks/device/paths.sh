# Sourced by the device scripts: where things live on the GPU machine, derived, not hard-coded.
# - site: the Python prefix Warp's part-B install.sh puts first on PYTHONPATH (our wheels go there
#   too); remembered in the machine's temp dir for later calls that do not carry .device/warp-b.
# - gpu_data: the unpacked training data (lease.sh), in the machine's temp dir, or $GPU_DATA.
tmp=$(python3 -c 'import tempfile; print(tempfile.gettempdir())')
marker="$tmp/sfpt_device_site"
if [ -f .device/warp-b/install.sh ] && source .device/warp-b/install.sh >/dev/null 2>&1; then
  site=${PYTHONPATH%%:*}
  echo "$site" > "$marker"
elif [ -f "$marker" ]; then
  site=$(cat "$marker")
else
  echo "paths.sh: Warp is not installed on this machine: run the lease's first two calls" >&2
  return 1
fi
export PYTHONPATH=$site:$PWD PYTHONUNBUFFERED=1
gpu_data=${GPU_DATA:-$tmp/sfpt_gpu_data}

# Training data and anny settings for the CPU data workers (no Warp CPU backend there).
sfpt_data_env() {
  export ANNY_CACHE_DIR=$gpu_data/anny_cache SFPT_MOTION_BANK=$gpu_data/motion_bank.safetensors \
         SFPT_CHARACTERS_PACK=$gpu_data/characters_train.safetensors SFPT_ANNY_SKINNING=lbs
}

# Install wheels (a folder of .whl files) into $site, and make kernels/ importable as sfpt_kernels.
sfpt_install() {
  python3 -m pip install -q --no-index --no-deps --no-compile --target "$site" "$1"/*.whl
  ln -sfn "$PWD/kernels" "$site/sfpt_kernels"  # the kernels/ directory is imported as sfpt_kernels
}

# The second call of a lease (lease.sh, quick.sh), carrying .gpuwhl_min, .annyslim and .gpuz:
# installs the wheels and the slim anny, unpacks the data, makes the tests run on CUDA only with
# the data settings, and sets $out (the results folder, $OUT on the machine).
sfpt_lease_setup() {
  sfpt_install .gpuwhl_min
  tar xzf .annyslim/anny-slim.tar.gz -C "$site"
  mkdir -p "$gpu_data" && tar xzf .gpuz/gpu.tar.gz -C "$gpu_data"
  export SFPT_TEST_DEVICES=cuda
  sfpt_data_env  # the anny cache etc. for the tests that build bodies (the slim anny has no mesh data)
  out=${OUT:-device_out}
  mkdir -p "$out"
  nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
}

