"""Write a weights file's inference settings (the buffers that travel with the weights), keeping
every learned tensor and the metadata as they are.

    python benchmarks/set_inference_options.py sfpt_warp/weights/sfpt_default.safetensors \
        --source-fit 10,0.1 [--fit-whole 0.03] [--correction 1,1] [--upright 40,80] [--out OTHER.safetensors]

``--source-fit STEPS,MU``: the joint LBS fit of the source transforms (``SFPT.source_fit_setting``);
``--fit-whole MU|off``: that fit's μ for sources in one main piece (``SFPT.source_fit_whole``);
``--correction A_ROT,A_TRANS``: the decoder's self-correction; ``--upright START,FULL``: undoing the
source's global motion (``SFPT.upright_setting``, degrees; 0,0 = off). Chosen on the validation split with
``benchmarks/val_variants.py``. The file is written atomically (in place unless ``--out``).
"""

from __future__ import annotations

import argparse

from _args import number_pair  # benchmarks/_args.py, beside this script
from safetensors import safe_open


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("weights")
    p.add_argument("--source-fit", default=None, metavar="STEPS,MU", type=number_pair(int, float, "STEPS,MU"))
    p.add_argument("--fit-whole", default=None, metavar="MU|off", type=lambda v: "off" if v == "off" else float(v))
    p.add_argument("--correction", default=None, metavar="A_ROT,A_TRANS", type=number_pair(float, float, "A_ROT,A_TRANS"))
    p.add_argument("--upright", default=None, metavar="START,FULL", type=number_pair(float, float, "START,FULL"))
    p.add_argument("--out", default=None)
    a = p.parse_args(argv)

    from sfpt_warp.checkpoint import save_tensors
    from sfpt_warp.transfer import load_model

    with safe_open(a.weights, "pt") as f:
        meta = f.metadata() or {}
    model = load_model(a.weights, "cpu")  # checks keys and shapes
    if a.source_fit is not None:
        model.source_fit_setting = a.source_fit
    if a.fit_whole is not None:
        model.source_fit_whole = None if a.fit_whole == "off" else a.fit_whole
    if a.correction is not None:
        model.decoder.correction = a.correction
    if a.upright is not None:
        model.upright_setting = a.upright
    save_tensors(a.out or a.weights, model.state_dict(), metadata=meta)
    print(f"{a.out or a.weights}: source fit {model.source_fit_setting} (one-piece sources: μ {model.source_fit_whole}), "
          f"self-correction {model.decoder.correction}, "
          f"upright {model.upright_setting}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
