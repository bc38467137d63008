#!/usr/bin/env bash
# On the GPU machine: add the anny wheel to the /tmp/site prefix made by kernels.sh.
set -euo pipefail
python3 -m pip install -q --no-index --no-deps --no-compile --target /tmp/site .annywhl/*.whl
PYTHONPATH=/tmp/site python3 -c "import anny; print('anny ok')"
