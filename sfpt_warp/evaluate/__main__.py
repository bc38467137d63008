"""``python -m sfpt_warp.evaluate ...`` = ``sfpt eval ...``."""

import sys

from sfpt_warp.errors import InputError
from sfpt_warp.evaluate.harness import main_eval

try:
    sys.exit(main_eval(sys.argv[1:]))
except InputError as e:
    print(f"sfpt eval: error: {e}", file=sys.stderr)
    sys.exit(2)
