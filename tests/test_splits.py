"""Fixed splits: disjoint clips, bodies and character groups; deterministic; whole units kept."""

from __future__ import annotations

import json

import pytest

from sfpt_warp.data import splits as S
from sfpt_warp.data.characters import GROUPS
from sfpt_warp.errors import InputError


def _fake_names() -> list[str]:
    """Bandai-style and CMU-style clip names: 4 contents x 10 styles x 2 takes, 3 one-style
    contents, a CMU subject with 3 takes and one with 1."""
    out = []
    for content in ("walk", "run", "bow", "wave-left-hand"):
        for style in ("active", "angry", "sad", "proud", "old", "giant", "happy", "tired", "musical", "normal"):
            for take in (1, 2):
                out.append(f"bandai-namco/dataset-1/dataset-1_{content}_{style}_{take:03d}")
    for content in ("kick", "punch", "slash"):
        out.append(f"bandai-namco/dataset-1/dataset-1_{content}_normal_001")
    out += ["cmu/131_01", "cmu/131_02", "cmu/131_03", "cmu/01_01"]
    return out


def _unit(name: str) -> tuple:
    stem = name.rsplit("/", 1)[-1].split("_")
    return tuple(stem[:3]) if name.startswith("bandai") else (name,)


def test_motion_assignment_rules():
    names = _fake_names()
    a = S.assign_motion_clips(names, seed=0)
    assert sorted(a) == sorted(names) and set(a.values()) == {"train", "val", "test"}
    # all takes of a content x style land in one split
    by_unit: dict[tuple, set] = {}
    for n, s in a.items():
        by_unit.setdefault(_unit(n), set()).add(s)
    assert all(len(v) == 1 for v in by_unit.values())
    # per content of 10 styles: round(1.5) = 2 styles val, 2 test, 6 train
    for content in ("walk", "run", "bow", "wave-left-hand"):
        per_style = [next(iter(v)) for u, v in by_unit.items() if u[1:2] == (content,)]
        assert len(per_style) == 10 and per_style.count("test") == 2 and per_style.count("val") == 2
    # one-style contents pooled: one val, one test, the rest train
    pooled = [a[f"bandai-namco/dataset-1/dataset-1_{c}_normal_001"] for c in ("kick", "punch", "slash")]
    assert sorted(pooled) == ["test", "train", "val"]
    # CMU: last take of a 3-take subject is test, the one before val; a single take trains
    assert (a["cmu/131_03"], a["cmu/131_02"], a["cmu/131_01"], a["cmu/01_01"]) == ("test", "val", "train", "train")


def test_motion_assignment_is_deterministic_and_seeded():
    names = _fake_names()
    a0 = S.assign_motion_clips(names, seed=0)
    assert S.assign_motion_clips(list(reversed(names)), seed=0) == a0  # order does not matter
    assert S.assign_motion_clips(names, seed=1) != a0  # another seed, another split


def test_bodies_and_groups_are_disjoint():
    ranges = {(s, k): S.get_split(s, motion_clips=[]).body_seed_range(k)
              for s in S.SPLITS for k in ("ordinary", "stylized")}
    keys = list(ranges)
    for i, ka in enumerate(keys):
        for kb in keys[i + 1:]:
            ra, rb = ranges[ka], ranges[kb]
            assert ra.stop <= rb.start or rb.stop <= ra.start, (ka, kb)
        assert len(ranges[ka]) > 0
    groups = {s: set(S.character_groups(s)) for s in S.SPLITS}
    assert not groups["train"] & groups["val"] and not groups["train"] & groups["test"]
    assert not groups["val"] & groups["test"]
    assert set().union(*groups.values()) == {g.name for g in GROUPS}
    assert {"kaykit_adventurers", "mesh2motion/human", "quaternius/animals"} <= groups["test"]
    files = {s: set(S.get_split(s, motion_clips=[]).character_files) for s in S.SPLITS}
    assert not files["train"] & files["test"] and not files["val"] & files["test"]
    with pytest.raises(InputError, match="unknown split"):
        S.get_split("holdout", motion_clips=[])


@pytest.mark.shared
def test_real_motion_split(shared_dir):
    splits = S.get_splits(seed=0, shared_dir=shared_dir)
    clips = {k: set(v.motion_clips) for k, v in splits.items()}
    every = S.list_motion_clips(shared_dir / "data" / "motion")
    assert len(every) == 388  # data/motion/README.md
    assert not clips["train"] & clips["val"] and not clips["train"] & clips["test"]
    assert not clips["val"] & clips["test"]
    assert set().union(*clips.values()) == set(every)
    for part in ("dataset-1", "dataset-2", "cmu/"):
        assert any(part in n for n in clips["test"]) and any(part in n for n in clips["train"])
    assert 0.1 < len(clips["test"]) / len(every) < 0.2
    again = S.get_splits(seed=0, shared_dir=shared_dir)
    assert {k: v.motion_clips for k, v in again.items()} == {k: v.motion_clips for k, v in splits.items()}


@pytest.mark.shared
def test_dump_prints_json(shared_dir, capsys):
    assert S.main(["--dump", "--shared", str(shared_dir)]) == 0
    d = json.loads(capsys.readouterr().out)
    assert set(d) == {"train", "val", "test"} and d["test"]["character_groups"][0] == "kaykit_adventurers"
    assert S.main(["--dump", "--shared", str(shared_dir / "nowhere")]) == 2
