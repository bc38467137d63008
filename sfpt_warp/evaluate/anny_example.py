"""Runnable example: the baselines on held-out anny pairs (test bodies x test motion clips).

    python -m sfpt_warp.evaluate.anny_example --n 48 --out anny_eval   # needs the shared folder

Uses ``sfpt_warp.data`` (splits, motion bank, anny pair sampler) only here, imported lazily, so
the harness itself depends on nothing but PairSample. Also registers the dataset ``anny-test``
for ``sfpt eval --datasets anny-test``.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from sfpt_warp.errors import InputError


def anny_test_pairs(n: int = 48, shared_dir=None, n_clips: int = 4, seed: int = 0, kind: str = "ordinary",
                    progress: bool | None = None) -> list:
    """``n`` paired samples: two different test-split anny bodies in the same test-clip frame.

    Args:
        n: number of pairs; shared_dir: the shared folder (default $SFPT_SHARED_DIR).
        n_clips: how many of the test split's motion clips to retarget (the first ones, sorted).
        seed: the sampler's seed; kind: "ordinary" or "stylized" body seeds of the split.
    """
    try:
        from sfpt_warp.data.anny_pairs import AnnyPairSampler
        from sfpt_warp.data.motion_bank import MotionBank
        from sfpt_warp.data.splits import get_split
    except ImportError as e:  # pragma: no cover - data layer missing
        raise InputError(f"anny pairs need sfpt_warp.data's anny modules ({e})") from e
    split = get_split("test", shared_dir=shared_dir)
    clips = list(split.motion_clips)[:n_clips]
    if not clips:
        raise InputError("the test split has no motion clips (is the shared folder's data/motion there?)")
    base = shared_dir if shared_dir is not None else os.environ.get("SFPT_SHARED_DIR")
    if base is None:
        raise InputError("no shared data folder: pass --shared-dir or set SFPT_SHARED_DIR")
    bank = MotionBank.from_bvh(Path(base) / "data" / "motion", clips, progress=progress)
    sampler = AnnyPairSampler(bank, split.body_seed_range(kind), stylize=0.0 if kind == "ordinary" else 1.0,
                              seed=seed, model=None)
    pairs = sampler.sample(n)
    for i, p in enumerate(pairs):
        p.meta["id"] = f"{i}:{p.meta['clip']}#{p.meta['frame']}"
    return pairs


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description="Evaluate the baselines on held-out anny pairs.")
    p.add_argument("--n", type=int, default=48)
    p.add_argument("--clips", type=int, default=4)
    p.add_argument("--kind", default="ordinary", choices=["ordinary", "stylized"])
    p.add_argument("--shared-dir", default=None)
    p.add_argument("--out", default="anny_eval")
    a = p.parse_args(argv)
    from sfpt_warp.evaluate import NNDisplacement, RestBaseline, RotationFieldTransfer, evaluate
    from sfpt_warp.evaluate.report import markdown_tables

    pairs = anny_test_pairs(a.n, a.shared_dir, a.clips, kind=a.kind)
    res = evaluate([RestBaseline(), NNDisplacement(), RotationFieldTransfer()], {f"anny-test-{a.kind}": pairs}, a.out)
    print(markdown_tables(res))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
