"""Argument types shared by the benchmark scripts (imported as ``_args``: the scripts run as
``python benchmarks/NAME.py``, so this folder is on ``sys.path``)."""

from __future__ import annotations

import argparse


def number_pair(first=float, second=float, name: str = "A,B"):
    """An argparse ``type`` for "A,B": two numbers, parsed as ``first`` and ``second``.

    ``number_pair(int, float, "STEPS,MU")("10,0.1") == (10, 0.1)``; anything else (one value,
    three, text, "10;0.1") is an argparse error naming the expected form, not a traceback.
    """

    def parse(text: str):
        parts = text.split(",")
        try:
            if len(parts) != 2:
                raise ValueError
            return first(parts[0]), second(parts[1])
        except ValueError:
            kinds = f"{first.__name__},{second.__name__}"
            raise argparse.ArgumentTypeError(f"expected {name} ({kinds}, e.g. 10,0.1), got {text!r}") from None

    return parse
