"""Fixed train / val / test splits: motion clips, anny body seeds, rigged character groups.

See docs/splits.md for the rules and the reasons. Everything is deterministic: clip names are
read from the motion folder at run time and sorted; a split depends only on that list and the
seed. ``python -m sfpt_warp.data.splits --dump`` prints the three splits as JSON.

Clip names are paths relative to ``<shared>/data/motion`` without ``.bvh`` (as in
``sfpt_warp.data.motion_bank``), e.g. ``bandai-namco/dataset-1/dataset-1_bow_active_001``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sfpt_warp.data.characters import GROUPS, all_files
from sfpt_warp.errors import InputError

SPLITS = ("train", "val", "test")
MOTION_SUBDIR = Path("data") / "motion"
HOLDOUT_FRACTION = 0.15  # of a content's styles, for val and for test each

# anny bodies: (start, stop) seed ranges per split and kind; disjoint by construction.
# "ordinary": sample_body(seed) without stylisation; "stylized": sample_body(seed, stylize=1).
BODY_SEEDS: dict[str, dict[str, tuple[int, int]]] = {
    "train": {"ordinary": (0, 1_000_000), "stylized": (1_000_000, 2_000_000)},
    "val": {"ordinary": (2_000_000, 2_000_256), "stylized": (2_100_000, 2_100_256)},
    "test": {"ordinary": (3_000_000, 3_000_512), "stylized": (3_100_000, 3_100_512)},
}

# rigged characters: whole groups, never split inside a group (pairs live inside groups)
TEST_GROUPS = ("kaykit_adventurers", "mesh2motion/human", "quaternius/animals")
VAL_GROUPS = ("quaternius/cyberpunk", "mesh2motion/fox")


@dataclass(frozen=True)
class Split:
    """One split.

    Attributes:
        name: "train", "val" or "test"; seed: the seed the clip assignment used.
        motion_clips: sorted clip names (relative to data/motion, no suffix).
        body_seeds: {"ordinary" | "stylized": (start, stop)} anny body seed ranges.
        character_groups: names of the character groups (sfpt_warp.data.characters.GROUPS).
    """

    name: str
    seed: int
    motion_clips: tuple[str, ...]
    body_seeds: dict[str, tuple[int, int]]
    character_groups: tuple[str, ...]

    @property
    def character_files(self) -> list[str]:
        """The split's character files (relative to data/characters)."""
        return all_files(self.character_groups)

    def body_seed_range(self, kind: str = "ordinary") -> range:
        """The seeds of ``kind`` ("ordinary" or "stylized") as a range."""
        if kind not in self.body_seeds:
            raise InputError(f"unknown body kind {kind!r}; kinds: {', '.join(self.body_seeds)}")
        return range(*self.body_seeds[kind])

    def to_dict(self) -> dict:
        return {"name": self.name, "seed": self.seed, "motion_clips": list(self.motion_clips),
                "body_seeds": {k: list(v) for k, v in self.body_seeds.items()},
                "character_groups": list(self.character_groups), "character_files": self.character_files}


# ----------------------------------------------------------------------------- motion clips


def list_motion_clips(motion_dir: str | Path) -> list[str]:
    """Sorted clip names (relative paths without ``.bvh``) of every BVH under ``motion_dir``."""
    root = Path(motion_dir)
    if not root.is_dir():
        raise InputError("motion folder not found; pass the shared folder or set SFPT_SHARED_DIR", str(root))
    return sorted(p.relative_to(root).with_suffix("").as_posix() for p in root.rglob("*.bvh"))


def _unit_of(name: str) -> tuple[str, ...]:
    """The unit that is never split: Bandai Namco (dataset, content, style) — all takes of a
    content x style together; CMU (subject, take) — one file; anything else: the file."""
    stem = name.rsplit("/", 1)[-1]
    parts = stem.split("_")
    if stem.startswith("dataset-") and len(parts) >= 4:
        return ("bandai", parts[0], parts[1], parts[2])
    if "cmu/" in name or name.startswith("cmu"):
        return ("cmu", parts[0], parts[1] if len(parts) > 1 else "")
    return ("other", name)


def _rng(seed: int, key: str) -> np.random.Generator:
    """A generator fixed by the seed and a string key (crc32: stable across runs and machines)."""
    return np.random.default_rng([int(seed), zlib.crc32(key.encode())])


def assign_motion_clips(names: list[str], seed: int = 0) -> dict[str, str]:
    """Clip name -> "train" | "val" | "test".

    Bandai Namco: per (dataset, content), the styles are shuffled (seeded) and 15 % go to val,
    15 % to test (at least one each where a content has >= 3 styles); contents with fewer
    styles are pooled per dataset as whole contents, one to val and one to test. All takes of a
    content x style stay together. CMU: per subject with >= 3 takes, the last take is test and
    the one before val. Other files: by a stable hash of the name (70 / 15 / 15).
    """
    names = sorted(set(names))
    units: dict[tuple, list[str]] = {}
    for n in names:
        units.setdefault(_unit_of(n), []).append(n)
    out: dict[tuple, str] = {}
    bandai: dict[tuple, list[tuple]] = {}
    cmu: dict[str, list[tuple]] = {}
    for u in units:
        if u[0] == "bandai":
            bandai.setdefault(u[1:3], []).append(u)
        elif u[0] == "cmu":
            cmu.setdefault(u[1], []).append(u)
        else:
            h = zlib.crc32(f"{seed}:{u[1]}".encode()) % 100
            out[u] = "train" if h < 70 else "val" if h < 85 else "test"
    pooled: dict[str, list[list[tuple]]] = {}
    for (dataset, content), us in sorted(bandai.items()):
        us = sorted(us)
        if len(us) < 3:
            pooled.setdefault(dataset, []).append(us)
            continue
        order = _rng(seed, f"{dataset}/{content}").permutation(len(us))
        k = max(1, int(round(HOLDOUT_FRACTION * len(us))))
        for rank, i in enumerate(order):
            out[us[i]] = "test" if rank < k else "val" if rank < 2 * k else "train"
    for dataset, contents in sorted(pooled.items()):
        order = _rng(seed, f"{dataset}/pooled").permutation(len(contents))
        for rank, i in enumerate(order):
            split = ("test" if rank == 0 else "val" if rank == 1 else "train") if len(contents) >= 3 else "train"
            for u in contents[i]:
                out[u] = split
    for subject, us in sorted(cmu.items()):
        us = sorted(us)
        for i, u in enumerate(us):
            out[u] = ("test" if i == len(us) - 1 else "val" if i == len(us) - 2 else "train") if len(us) >= 3 else "train"
    return {n: out[u] for u, ns in units.items() for n in ns}


# ----------------------------------------------------------------------------- splits


def character_groups(name: str) -> tuple[str, ...]:
    """The character groups of split ``name``: test and val fixed, train = all others."""
    if name == "test":
        return TEST_GROUPS
    if name == "val":
        return VAL_GROUPS
    if name == "train":
        return tuple(g.name for g in GROUPS if g.name not in TEST_GROUPS + VAL_GROUPS)
    raise InputError(f"unknown split {name!r}; splits: {', '.join(SPLITS)}")


def _motion_dir(shared_dir) -> Path:
    base = shared_dir if shared_dir is not None else os.environ.get("SFPT_SHARED_DIR")
    if base is None:
        raise InputError("no shared data folder: pass shared_dir or set SFPT_SHARED_DIR")
    return Path(base) / MOTION_SUBDIR


def get_split(name: str, seed: int = 0, shared_dir: str | Path | None = None,
              motion_clips: list[str] | None = None) -> Split:
    """Split ``name`` ("train", "val" or "test").

    Args:
        seed: the motion assignment's seed (0 = the project's fixed split).
        shared_dir: the shared folder (default $SFPT_SHARED_DIR); its data/motion is listed.
        motion_clips: clip names to split instead of listing the folder.
    """
    groups = character_groups(name)
    names = list_motion_clips(_motion_dir(shared_dir)) if motion_clips is None else list(motion_clips)
    assigned = assign_motion_clips(names, seed)
    clips = tuple(sorted(n for n, s in assigned.items() if s == name))
    return Split(name, int(seed), clips, dict(BODY_SEEDS[name]), groups)


def get_splits(seed: int = 0, shared_dir: str | Path | None = None) -> dict[str, Split]:
    """All three splits."""
    names = list_motion_clips(_motion_dir(shared_dir))
    return {s: get_split(s, seed, motion_clips=names) for s in SPLITS}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m sfpt_warp.data.splits", description=__doc__.split("\n")[0])
    ap.add_argument("--dump", action="store_true", help="print the three splits as JSON")
    ap.add_argument("--seed", type=int, default=0, help="motion assignment seed (default 0)")
    ap.add_argument("--shared", default=None, help="shared folder (default $SFPT_SHARED_DIR)")
    args = ap.parse_args(argv)
    if not args.dump:
        ap.print_help()
        return 0
    try:
        splits = get_splits(args.seed, args.shared)
    except InputError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    json.dump({k: v.to_dict() for k, v in splits.items()}, sys.stdout, indent=1)
    sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
