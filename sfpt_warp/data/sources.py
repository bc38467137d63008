"""Named data sources for training and validation: ``make_source({"kind": ..., **kw}, split, seed, device)``.

Every source has ``sample(n, rng) -> list[PairSample]`` (``rng``: a numpy Generator; the same rng
state gives the same samples, which makes resumed training reproduce its data stream). Kinds:

- ``anny``: pairs of anny bodies in the same retargeted mocap pose (the AMASS role). Options:
  ``stylize`` (probability of cartoon proportions for a body of the ordinary pool),
  ``stylized_fraction`` (share of characters drawn from the split's strongly stylized pool: the
  Mixamo role), ``paired`` (False: no target ground truth, cycle-loss data), ``rest_variation``,
  ``clip_prefixes`` (keep only clips whose name starts with one of these, e.g. ``["cmu/"]`` for
  freely licensed motion only), ``remesh`` (probability that a body gets a new topology:
  ``sfpt_warp.data.remesh``; or a dict of ``RemeshConfig`` fields), ``mirror`` (probability
  that the whole pair is mirrored left-right) and ``heading`` (the pair turned about +Y by up to
  this many degrees): ``sfpt_warp.data.augment``, off by default.
- ``rest_only``: a posed anny source and an *unpaired* rest-only target (the RigNet role): the
  split's rigged characters (``characters_pack`` file, or read from the shared folder) and
  stylized anny bodies, half and half (``character_fraction``); ``remesh``, ``mirror`` and
  ``heading`` as for ``anny``.
- ``character_pairs``: rigged characters of the split posed by their own clips, with ground
  truth: the ground-truth pairs of the split's groups (two characters of one skeleton in the same
  clip and time, either direction) with probability ``cross``, else a character onto itself (a
  self pair: the target is the source's own rest, its ground truth the source's pose). Needs the
  shared folder (``shared_dir`` or $SFPT_SHARED_DIR); ``mirror`` and ``heading`` as for ``anny``.
- ``toy``: procedural capsule characters (sfpt_warp.data.toy), for tests and smoke runs.

Where the files come from: ``bank`` (the retargeted motion bank, ``benchmarks/build_motion_bank.py``;
default ``$SFPT_MOTION_BANK``), ``characters_pack`` (``pack_characters`` below; default
``$SFPT_CHARACTERS_PACK``), else the shared folder ($SFPT_SHARED_DIR or ../shared).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np
import torch

from ..errors import InputError
from .sample import Character, PairSample

_BANKS: dict[str, object] = {}


def _bank(path: str | None):
    from .motion_bank import MotionBank

    path = path or os.environ.get("SFPT_MOTION_BANK")
    if not path:
        raise InputError("no motion bank: pass 'bank' in the source spec or set $SFPT_MOTION_BANK "
                         "(build one with benchmarks/build_motion_bank.py)")
    if path not in _BANKS:
        if not Path(path).is_file():
            raise InputError("motion bank file not found", path=path)
        _BANKS[path] = MotionBank.load(path)
    return _BANKS[path]


class AnnySource:
    """anny pairs from a split's clips and body seeds (see module docstring)."""

    def __init__(self, split: str, seed: int, device: str, bank: str | None = None, stylize: float = 0.0,
                 stylized_fraction: float = 0.0, paired: bool = True, rest_variation: bool = True,
                 clip_prefixes: list[str] | None = None, remesh: float | dict = 0.0,
                 mirror: float = 0.0, heading: float = 0.0):
        from .anny_pairs import AnnyPairSampler
        from .augment import PairAugment
        from .remesh import RemeshConfig
        from .splits import get_split

        b = _bank(bank)
        sp = get_split(split, seed=seed, motion_clips=list(b.names))
        clips = [c for c in sp.motion_clips if c in set(b.names)
                 and (not clip_prefixes or any(c.startswith(p) for p in clip_prefixes))]
        if not clips:
            raise InputError(f"no motion clip of the {split} split matches {clip_prefixes}")
        self.sampler = AnnyPairSampler(
            b, sp.body_seed_range("ordinary"), clips=clips, stylize=stylize,
            stylized_seeds=sp.body_seed_range("stylized"), stylized_fraction=stylized_fraction,
            rest_variation=rest_variation, paired=paired, device=device, seed=seed)
        if isinstance(remesh, dict):
            remesh = {k: tuple(v) if isinstance(v, list) else v for k, v in remesh.items()}
        self.remesh = RemeshConfig(**remesh) if isinstance(remesh, dict) else RemeshConfig(probability=float(remesh))
        self._templates = None
        self._seed = seed
        self.augment = PairAugment(mirror, heading)

    def remesh_templates(self) -> list:
        """The re-meshing templates (``remesh.templates`` > 0), built once on a fixed reference
        body (seed 0 of the ordinary pool's generator, at rest): the same on every process."""
        if self._templates is None:
            from .anny_pairs import PoseRef
            from .remesh import build_templates

            body = self.sampler.bodies([0], stylize=0.0)
            clip = self.sampler.bank.clips[0].name
            rest, _, _ = self.sampler.meshes(body, [PoseRef(clip, 0)])
            self._templates = build_templates(rest[0].float().cpu().numpy(), self.sampler.faces,
                                              self.remesh.templates, self._seed, self.remesh)
        return self._templates

    def _augmented(self, samples: list[PairSample], rngs) -> list[PairSample]:
        """Re-meshed (``remesh``), then mirrored / turned (``mirror``, ``heading``)."""
        if self.remesh.probability > 0:
            from .remesh import remesh_sample

            templates = self.remesh_templates() if self.remesh.templates > 0 else None
            samples = [remesh_sample(s, r, self.remesh, templates) for s, r in zip(samples, rngs)]
        return self.augment(samples, rngs)

    def sample(self, n: int, rng: np.random.Generator) -> list[PairSample]:
        self.sampler.rng = rng
        return self._augmented(self.sampler.sample(n), [rng] * n)

    def sample_each(self, rngs: list[np.random.Generator]) -> list[PairSample]:
        """One sample per generator (each drawn from its own rng), generated in one batch."""
        src, tgt, poses = [], [], []
        for r in rngs:
            self.sampler.rng = r
            s, t, p = self.sampler.draw(1)
            src += s
            tgt += t
            poses += p
        return self._augmented(self.sampler.generate(src, tgt, poses), rngs)


def pack_characters(path: str | os.PathLike, split: str, shared_dir: str | None = None) -> int:
    """Write the rest meshes of ``split``'s rigged characters (network resolution and space) to one
    .safetensors file, for machines without the shared folder. Returns the number of characters."""
    from safetensors.torch import save_file

    from .characters import all_files, load_character
    from .splits import get_split

    sp = get_split(split, shared_dir=shared_dir)
    tensors, names = {}, []
    for i, f in enumerate(all_files(sp.character_groups)):
        ch = load_character(f, shared_dir).character
        tensors[f"{i}.rest"] = torch.as_tensor(np.asarray(ch.rest, np.float32))
        tensors[f"{i}.faces"] = torch.as_tensor(np.asarray(ch.faces, np.int64))
        tensors[f"{i}.labels"] = torch.as_tensor(np.asarray(ch.labels if ch.labels is not None else
                                                            np.full(len(ch.rest), -1), np.int64))
        names.append(ch.name)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    save_file(tensors, str(path), metadata={"names": json.dumps(names), "split": split})
    return len(names)


def load_character_pack(path: str | os.PathLike) -> list[Character]:
    """Inverse of :func:`pack_characters` (safetensors only: no pickle)."""
    from safetensors import safe_open

    if not Path(path).is_file():
        raise InputError("characters pack not found", path=path)
    with safe_open(str(path), framework="pt") as f:
        names = json.loads(f.metadata()["names"])
        return [Character(name=n, rest=f.get_tensor(f"{i}.rest").numpy(), faces=f.get_tensor(f"{i}.faces").numpy(),
                          labels=f.get_tensor(f"{i}.labels").numpy()) for i, n in enumerate(names)]


class RestOnlySource:
    """Posed anny sources with unpaired rest-only targets (rigged characters or stylized anny)."""

    def __init__(self, split: str, seed: int, device: str, bank: str | None = None,
                 characters_pack: str | None = None, character_fraction: float = 0.5,
                 shared_dir: str | None = None, clip_prefixes: list[str] | None = None,
                 remesh: float | dict = 0.0, mirror: float = 0.0, heading: float = 0.0):
        from .augment import PairAugment

        self.anny = AnnySource(split, seed, device, bank=bank, stylize=0.3, stylized_fraction=0.5, paired=False,
                               clip_prefixes=clip_prefixes, remesh=remesh)
        self.augment = PairAugment(mirror, heading)  # after the target swap: characters too
        pack = characters_pack or os.environ.get("SFPT_CHARACTERS_PACK")
        if pack:
            self.characters = load_character_pack(pack)
        else:
            from .characters import rest_characters
            from .splits import get_split

            self.characters = rest_characters(get_split(split, shared_dir=shared_dir).character_groups,
                                              shared_dir, progress=False)
        self.character_fraction = character_fraction if self.characters else 0.0

    def sample(self, n: int, rng: np.random.Generator) -> list[PairSample]:
        return self.augment(self._swap_targets(self.anny.sample(n, rng), [rng] * n), [rng] * n)

    def sample_each(self, rngs: list[np.random.Generator]) -> list[PairSample]:
        return self.augment(self._swap_targets(self.anny.sample_each(rngs), rngs), rngs)

    def _swap_targets(self, samples: list[PairSample], rngs) -> list[PairSample]:
        """Replace each target by a rigged rest-only character with probability character_fraction."""
        out = list(samples)
        for i, (s, rng) in enumerate(zip(samples, rngs)):
            if rng.uniform() < self.character_fraction:
                tgt = self.characters[int(rng.integers(len(self.characters)))]
                out[i] = PairSample(s.src, s.src_posed, tgt, None, meta={**s.meta, "target": tgt.name})
        return out


class CharacterPairSource:
    """Paired rigged characters of a split: ground-truth pairs and self pairs (module docstring).
    Numpy on the CPU throughout; its randomness is the generator each ``sample`` call is given."""

    def __init__(self, split: str, shared_dir: str | None = None, cross: float = 0.5,
                 mirror: float = 0.0, heading: float = 0.0):
        from .augment import PairAugment
        from .characters import GtPair, get_group, pair_clips
        from .splits import get_split

        if not 0.0 <= float(cross) <= 1.0:
            raise InputError(f"character_pairs: cross must be a probability in [0, 1], got {cross}")
        self.shared_dir = shared_dir or os.environ.get("SFPT_SHARED_DIR")
        if not self.shared_dir:
            raise InputError("character_pairs needs the shared data folder: pass shared_dir or set $SFPT_SHARED_DIR")
        groups = [get_group(g) for g in get_split(split, shared_dir=self.shared_dir).character_groups]
        self.cross_pairs = [(p, swap) for g in groups for p in g.pairs for swap in (False, True)]
        self.self_pairs = [(GtPair(f, f, "exact"), False) for g in groups for f in g.files]
        self.clips = {}
        for p, _ in self.cross_pairs + self.self_pairs:  # pairs no clip poses are dropped
            if p not in self.clips:
                self.clips[p] = pair_clips(p, self.shared_dir)
        self.cross_pairs = [x for x in self.cross_pairs if self.clips[x[0]]]
        self.self_pairs = [x for x in self.self_pairs if self.clips[x[0]]]
        if not self.self_pairs:
            raise InputError(f"character_pairs: no animated character in the {split} split")
        self.cross = float(cross) if self.cross_pairs else 0.0
        self.augment = PairAugment(mirror, heading)

    def _one(self, rng: np.random.Generator) -> PairSample:
        from .characters import clip_time_range, pair_sample

        pool = self.cross_pairs if rng.uniform() < self.cross else self.self_pairs
        pair, swap = pool[int(rng.integers(len(pool)))]
        clips = self.clips[pair]
        clip = clips[int(rng.integers(len(clips)))]
        t0, t1 = clip_time_range(pair, clip, self.shared_dir)
        t = float(rng.uniform(t0, t1)) if t1 > t0 else float(t0)
        return pair_sample(pair, clip, t, self.shared_dir, swap=swap)

    def sample(self, n: int, rng: np.random.Generator) -> list[PairSample]:
        return self.augment([self._one(rng) for _ in range(n)], [rng] * n)

    def sample_each(self, rngs: list[np.random.Generator]) -> list[PairSample]:
        return self.augment([self._one(r) for r in rngs], rngs)


def make_source(spec: dict, split: str = "train", seed: int = 0, device: str = "cpu"):
    """Build the source that ``spec`` describes for ``split`` (train / val / test)."""
    spec = dict(spec)
    kind = spec.pop("kind", None)
    if kind == "toy":
        from .toy import ToySource

        base = {"train": 0, "val": 1000, "test": 2000}[split]
        n = spec.pop("n_characters", 64)
        return ToySource(seeds=range(base, base + n), **spec)
    if kind == "anny":
        return AnnySource(split, seed, device, **spec)
    if kind == "rest_only":
        return RestOnlySource(split, seed, device, **spec)
    if kind == "character_pairs":
        return CharacterPairSource(split, **spec)
    raise InputError(f"unknown data source kind {kind!r} (anny, rest_only, character_pairs, toy)")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m sfpt_warp.data.sources",
                                 description="Pack a split's rigged characters for a machine without the shared folder.")
    ap.add_argument("--pack-characters", required=True, help="output .safetensors")
    ap.add_argument("--split", default="train")
    ap.add_argument("--shared-dir", default=None)
    a = ap.parse_args(argv)
    try:
        n = pack_characters(a.pack_characters, a.split, a.shared_dir)
    except InputError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"packed {n} characters into {a.pack_characters}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
