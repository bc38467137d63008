#!/usr/bin/env bash
# On the GPU machine: add the anny wheel to the Python prefix kernels.sh installed into.
set -euo pipefail
source benchmarks/device/paths.sh
python3 -m pip install -q --no-index --no-deps --no-compile --target "$site" .annywhl/*.whl
python3 -c "import anny; print('anny ok')"
