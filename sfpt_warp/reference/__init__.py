"""Plain-torch references of every op in ``sfpt_warp.ops``: the readable oracle and the benchmark baseline."""
