"""benchmarks/_args.py: the "A,B" argument type of the benchmark scripts."""

import subprocess
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"
sys.path.insert(0, str(BENCH))
from _args import number_pair  # noqa: E402


def test_number_pair_parses_two_typed_numbers():
    assert number_pair(int, float, "STEPS,MU")("10,0.1") == (10, 0.1)
    assert number_pair()("-1,2.5e-3") == (-1.0, 0.0025)
    assert isinstance(number_pair(int, float)("3,1")[0], int)


@pytest.mark.parametrize("text", ["10", "1,2,3", "a,b", "10;0.1", "1.5,2", ""])
def test_number_pair_rejects_with_the_expected_form(text):
    import argparse

    with pytest.raises(argparse.ArgumentTypeError, match=r"expected STEPS,MU \(int,float"):
        number_pair(int, float, "STEPS,MU")(text)


def test_script_reports_a_bad_pair_as_a_usage_error():
    """A script given a malformed pair exits 2 with argparse's one-line message, no traceback."""
    r = subprocess.run([sys.executable, str(BENCH / "set_inference_options.py"), "w.safetensors",
                        "--source-fit", "10"], capture_output=True, text=True)
    assert r.returncode == 2
    assert "--source-fit: expected STEPS,MU" in r.stderr and "Traceback" not in r.stderr
