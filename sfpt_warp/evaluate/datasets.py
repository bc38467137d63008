"""Evaluation datasets of the project's splits, as lists of :class:`PairSample` (network space).

* :func:`anny_split_pairs` -- two different anny bodies of a split's seed pool ("ordinary" or
  "stylized") in the same frame of one of the split's motion clips (all the split's clips, frames
  uniform), with anny's part labels (fingers merged) for the semantic scores.
* :func:`character_pairs` -- ground-truth pairs of rigged characters sharing a skeleton
  (``sfpt_warp.data.characters``): every pair in both directions, several clips x times each.
  Test groups: humanoid = ``kaykit_adventurers`` + ``mesh2motion/human``, non-humanoid =
  ``quaternius/animals``.

Everything is deterministic given ``seed``. The data layer is imported on use only, so the
harness keeps depending on nothing but PairSample.
"""

from __future__ import annotations

import os
from dataclasses import replace
from pathlib import Path

import numpy as np

from sfpt_warp.data.sample import PairSample
from sfpt_warp.errors import InputError

HUMANOID_TEST_GROUPS = ("kaykit_adventurers", "mesh2motion/human")
ANIMAL_TEST_GROUPS = ("quaternius/animals",)


def _shared(shared_dir) -> Path:
    base = shared_dir if shared_dir is not None else os.environ.get("SFPT_SHARED_DIR")
    if base is None:
        raise InputError("no shared data folder: pass --shared-dir or set SFPT_SHARED_DIR")
    return Path(base)


def load_bank(clips: list[str], bank=None, shared_dir=None, progress: bool | None = None):
    """A MotionBank holding ``clips``.

    Args:
        clips: clip names (relative to data/motion, no suffix).
        bank: a ``.safetensors`` bank file (``benchmarks/build_motion_bank.py``); default
            ``$SFPT_MOTION_BANK``; if neither, the clips are retargeted from the shared folder's BVH
            files (slow: ~3 s a clip).
    Raises:
        InputError: the bank file is missing or lacks some of ``clips``.
    """
    from sfpt_warp.data.motion_bank import MotionBank

    path = bank if bank is not None else os.environ.get("SFPT_MOTION_BANK")
    if path:
        if not Path(path).is_file():
            raise InputError(f"motion bank file not found: {path}")
        b = MotionBank.load(path)
        missing = sorted(set(clips) - set(b.names))
        if missing:
            raise InputError(f"motion bank {path}: {len(missing)} clips of the split missing "
                             f"(e.g. {missing[:2]}); rebuild it with benchmarks/build_motion_bank.py")
        return b.subset(clips)
    return MotionBank.from_bvh(_shared(shared_dir) / "data" / "motion", clips, progress=progress)


def anny_split_pairs(n: int, split: str = "test", kind: str = "ordinary", shared_dir=None, bank=None,
                     seed: int = 0, n_clips: int | None = None, model=None,
                     progress: bool | None = None, root_motion: bool = False) -> list[PairSample]:
    """``n`` paired anny samples of ``split``: bodies from its ``kind`` seed pool, poses from its clips.

    Args:
        n: number of pairs; split: "train", "val" or "test".
        kind: "ordinary" (no stylisation) or "stylized" (every body cartoon-proportioned, from the
            split's stylized seed range).
        shared_dir: the shared folder (clip list; BVH files when no bank); bank: see :func:`load_bank`.
        seed: the sampler's seed (which bodies, clips, frames).
        n_clips: only the split's first ``n_clips`` clips (sorted names); None = all of them.
        model: an anny model to reuse (default: loaded on the CPU).
        root_motion: keep the clips' horizontal root motion (the hips' travel from the clip's
            first frame, in each body's leg lengths; default: the hips stay above their rest place).
    Returns:
        PairSamples with ``meta['id'] = "i:clip#frame"`` and the bodies' parameters in meta.
    """
    from sfpt_warp.data.anny_pairs import AnnyPairSampler
    from sfpt_warp.data.splits import get_split

    if kind not in ("ordinary", "stylized"):
        raise InputError(f"unknown anny body kind {kind!r}: use 'ordinary' or 'stylized'")
    sp = get_split(split, shared_dir=shared_dir)
    clips = list(sp.motion_clips)[:n_clips]
    if not clips:
        raise InputError(f"the {split} split has no motion clips (is the shared folder's data/motion there?)")
    b = load_bank(clips, bank, shared_dir, progress)
    sampler = AnnyPairSampler(b, sp.body_seed_range(kind), stylize=0.0 if kind == "ordinary" else 1.0,
                              seed=seed, model=model, root_motion=root_motion)
    pairs = sampler.sample(n)
    for i, p in enumerate(pairs):
        p.meta["id"] = f"{i}:{p.meta['clip']}#{p.meta['frame']}"
        p.meta["split"], p.meta["kind"] = split, kind
    return pairs


def _directed_pairs(groups) -> list[tuple]:
    from sfpt_warp.data.characters import get_group

    out = []
    for g in groups:
        for p in get_group(g).pairs:
            out += [(p, False), (p, True)]
    if not out:
        raise InputError(f"no ground-truth character pairs in groups {list(groups)}")
    return out


def character_pairs(groups, n: int = 48, shared_dir=None, seed: int = 0, keep_labels: bool = False,
                    progress: bool | None = None) -> list[PairSample]:
    """``n`` ground-truth cases of the rigged characters of ``groups``.

    Every pair of the groups is used in both directions (source a -> target b and b -> a), the
    ``n`` cases dealt round robin over these directed pairs; each case is a clip drawn at random
    (without repetition per directed pair while clips last) among those posing both characters,
    at a uniform random time in the clip's valid range.

    Args:
        groups: group names of ``sfpt_warp.data.characters.GROUPS``.
        n: number of cases; seed: the draw's seed.
        keep_labels: keep the rigs' joint labels; off by default because the harness's semantic
            score assumes one label space per dataset and different rigs' joint ids are not one.
    Returns:
        PairSamples with ``meta['id'] = "i:src->tgt:clip@t"``.
    """
    from tqdm import tqdm

    from sfpt_warp.data.characters import clip_time_range, pair_clips, pair_sample

    if n < 1:
        raise InputError(f"character_pairs: n must be >= 1, got {n}")
    directed = _directed_pairs(groups)
    sd = str(_shared(shared_dir))
    rng = np.random.default_rng([seed, 7])
    order: dict[int, list[str]] = {}
    out = []
    for i in tqdm(range(n), desc="character cases", disable=not progress if progress is not None else None):
        j = i % len(directed)
        pair, swap = directed[j]
        if not order.get(j):
            clips = pair_clips(pair, sd)
            if not clips:
                raise InputError(f"no clip poses both {pair.a} and {pair.b}")
            order[j] = list(rng.permutation(clips))
        clip = order[j].pop()
        t0, t1 = clip_time_range(pair, clip, sd)
        t = float(rng.uniform(t0, t1)) if t1 > t0 else float(t0)
        s = pair_sample(pair, clip, t, sd, swap=swap)
        if not keep_labels:
            s = replace(s, src=replace(s.src, labels=None), tgt=replace(s.tgt, labels=None))
        s.meta["id"] = f"{i}:{s.src.name.rsplit('/', 1)[-1]}->{s.tgt.name.rsplit('/', 1)[-1]}:{clip}@{t:.2f}"
        out.append(s)
    return out
