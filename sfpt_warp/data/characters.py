"""The rigged characters of ``<shared>/data/characters``: catalogue, ground-truth pairs, loading.

The catalogue (:data:`GROUPS`) is written from the collections' MANIFEST.md files: 14 groups,
51 characters (and 7 animation-only KayKit libraries). Ground-truth transfer pairs are the
"exact" and "near" skeleton matches of the manifests; a pair's motion comes either from each
file's own same-name clip (``clips_from=None``: the manifests found them identical or
delta-equivalent) or from one file's clips copied onto both by joint name, relative to each bind
pose (:func:`sfpt_warp.rig.gltf.retarget_clip`; the manifests' "copy clips by joint name").
"names-only" matches are not ground truth and are not listed as pairs.

Characters are brought to the network as :class:`sfpt_warp.data.sample.Character`: static
display meshes (no skin, no joint) dropped, welded by position, normalised by the bind (rest)
pose, decimated to <= 5k faces (``sfpt_warp.mesh.prepare.prepare_for_network``), labels =
argmax of the skin weights carried to the network's vertices.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np

from sfpt_warp.data.sample import Character, PairSample
from sfpt_warp.errors import InputError
from sfpt_warp.rig.gltf import Clip, RiggedCharacter, load_rigged, retarget_clip

CHARACTERS_SUBDIR = Path("data") / "characters"
MAX_FACES = 5000


@dataclass(frozen=True)
class GtPair:
    """Two characters that can be posed identically (ground truth for transfer).

    Attributes:
        a, b: files relative to the characters folder.
        match: "exact" (identical names and bind-local frames) or "near" (manifest's classes).
        clips_from: None = each file's own same-name clips; else the file (relative path) whose
            clips are copied onto both by joint name.
    """

    a: str
    b: str
    match: str
    clips_from: str | None = None


@dataclass(frozen=True)
class Group:
    """A collection of characters; pairs only inside a group.

    Attributes:
        name: e.g. "kaykit_adventurers", "quaternius/animals".
        files: character files relative to the characters folder.
        kind: "humanoid", "quadruped", "creature", "robot" or "mixed".
        licence: licence summary (per-file details: the collection's MANIFEST.md).
        pairs: ground-truth pairs.
        clip_files: animation-only files (no mesh) whose clips fit the group's skeleton.
    """

    name: str
    files: tuple[str, ...]
    kind: str
    licence: str
    pairs: tuple[GtPair, ...] = ()
    clip_files: tuple[str, ...] = ()


def _g(name, kind, licence, files, pairs=(), clip_files=(), prefix=None) -> Group:
    prefix = name if prefix is None else prefix
    full = lambda f: f"{prefix}/{f}"  # noqa: E731
    return Group(name, tuple(full(f) for f in files), kind, licence,
                 tuple(GtPair(full(a), full(b), m, None if c is None else full(c)) for a, b, m, c in pairs),
                 tuple(full(f) for f in clip_files))


_KK = ("Knight.glb", "Barbarian.glb", "Mage.glb")
_M2M_HUMAN = "human-mesh2motion-with-37-animations.glb"
_FOX = "fox-with-14-animations.glb"
_ANIMALS = ("Alpaca", "Bull", "Cow", "Deer", "Donkey", "Horse", "Stag")
_OWN, _COPY = None, "copy"

GROUPS: tuple[Group, ...] = (
    _g("kaykit_adventurers", "humanoid", "CC0", [f"adventurers/{f}" for f in _KK],
       [(f"adventurers/{a}", f"adventurers/{b}", "exact", None)
        for a, b in (("Knight.glb", "Barbarian.glb"), ("Knight.glb", "Mage.glb"), ("Barbarian.glb", "Mage.glb"))]),
    _g("kaykit_mannequin", "humanoid", "CC0", ["manny_med_mod.gltf"],
       clip_files=[f"Med_{n}.glb" for n in ("CombatMelee", "CombatRanged", "General", "MovementAdvanced",
                                           "MovementBasic", "Simulation", "Special")]),
    _g("mesh2motion/human", "humanoid", "CC0; sintel, bunny CC-BY",
       [f"human-{n}.glb" for n in ("male", "female", "sintel", "bunny", "zombie")] + [_M2M_HUMAN],
       [("human-male.glb", _M2M_HUMAN, "near", _M2M_HUMAN), ("human-female.glb", _M2M_HUMAN, "near", _M2M_HUMAN),
        ("human-male.glb", "human-female.glb", "near", _M2M_HUMAN)]),
    _g("mesh2motion/fox", "quadruped", "CC0; cat CC-BY",
       [_FOX] + [f"fox-{n}.glb" for n in ("dog", "panda", "cat", "horse")],
       [(_FOX, "fox-dog.glb", "near", _FOX), (_FOX, "fox-panda.glb", "near", _FOX),
        ("fox-dog.glb", "fox-panda.glb", "near", _FOX)]),
    _g("mesh2motion/bird", "creature", "CC0", ["bird-seagull-with-5-animations.glb", "bird-eagle.glb"],
       [("bird-seagull-with-5-animations.glb", "bird-eagle.glb", "near", "bird-seagull-with-5-animations.glb")]),
    _g("mesh2motion/kaiju", "creature", "CC0", ["kaiju-with-10-animations.glb", "kaiju-t-rex.glb"]),
    _g("mesh2motion/fish", "creature", "CC0", ["fish-shark-with-7-animations.glb", "fish-whale.glb"],
       [("fish-shark-with-7-animations.glb", "fish-whale.glb", "near", "fish-shark-with-7-animations.glb")]),
    _g("mesh2motion/singles", "creature", "CC0",
       [f"{n}-with-{k}-animations.glb" for n, k in (("horse", 14), ("dragon", 5), ("snake", 8), ("spider", 10))]),
    _g("quaternius/animals", "quadruped", "CC0", [f"{n}.glb" for n in _ANIMALS],
       [(f"{a}.glb", f"{b}.glb", m, None if c is None else f"{a}.glb") for a, b, m, c in (
           ("Bull", "Cow", "exact", _OWN), ("Bull", "Horse", "near", _OWN), ("Cow", "Horse", "near", _OWN),
           ("Deer", "Donkey", "near", _OWN),
           ("Alpaca", "Bull", "near", _COPY), ("Alpaca", "Cow", "near", _COPY), ("Alpaca", "Stag", "near", _COPY),
           ("Bull", "Donkey", "near", _COPY), ("Bull", "Stag", "near", _COPY), ("Cow", "Donkey", "near", _COPY),
           ("Cow", "Stag", "near", _COPY), ("Deer", "Stag", "near", _COPY), ("Donkey", "Horse", "near", _COPY),
           ("Donkey", "Stag", "near", _COPY), ("Horse", "Stag", "near", _COPY))]),
    _g("quaternius/dinosaurs", "creature", "CC0",
       [f"{n}.glb" for n in ("Trex", "Velociraptor", "Parasaurolophus", "Stegosaurus", "Triceratops", "Apatosaurus")]),
    _g("quaternius/space", "robot", "CC0", ["Mech_BarbaraTheBee.glb", "Mech_FinnTheFrog.glb"],
       [("Mech_BarbaraTheBee.glb", "Mech_FinnTheFrog.glb", "near", None)]),
    _g("quaternius/cyberpunk", "mixed", "CC0",
       ["Cyberpunk_Character.glb", "Cyberpunk_Enemy_2Legs.glb", "Cyberpunk_Enemy_Large.glb"],
       [("Cyberpunk_Enemy_2Legs.glb", "Cyberpunk_Enemy_Large.glb", "exact", "Cyberpunk_Enemy_2Legs.glb")]),
    _g("quaternius/misc", "mixed", "CC0",
       ["KnightCharacter.glb", "Platformer_Character.glb"] + [f"EasyEnemy_{n}.glb" for n in ("Frog", "Rat", "Spider", "Wasp")]),
    _g("singles", "mixed", "CC0; the Fox's rig and animation CC-BY 4.0", ["RobotExpressive.glb", "Fox_Classic.glb"]),
)


def get_group(name: str) -> Group:
    """The group called ``name``; InputError listing the names if unknown."""
    for g in GROUPS:
        if g.name == name:
            return g
    raise InputError(f"unknown character group {name!r}; groups: {', '.join(g.name for g in GROUPS)}")


def all_files(groups=None) -> list[str]:
    """Character files (relative paths) of ``groups`` (names or Groups; default: all)."""
    gs = GROUPS if groups is None else [get_group(g) if isinstance(g, str) else g for g in groups]
    return [f for g in gs for f in g.files]


def gt_pairs(groups=None) -> list[GtPair]:
    """Ground-truth pairs of ``groups`` (default: all)."""
    gs = GROUPS if groups is None else [get_group(g) if isinstance(g, str) else g for g in groups]
    return [p for g in gs for p in g.pairs]


def group_of(file: str) -> Group:
    """The group a character file belongs to."""
    for g in GROUPS:
        if file in g.files or file in g.clip_files:
            return g
    raise InputError(f"{file!r} is not in the character catalogue")


def characters_dir(shared_dir: str | Path | None = None) -> Path:
    """``<shared>/data/characters``; shared from the argument, else $SFPT_SHARED_DIR."""
    base = shared_dir if shared_dir is not None else os.environ.get("SFPT_SHARED_DIR")
    if base is None:
        raise InputError("no shared data folder: pass shared_dir or set SFPT_SHARED_DIR")
    root = Path(base) / CHARACTERS_SUBDIR
    if not root.is_dir():
        raise InputError(f"no {CHARACTERS_SUBDIR} folder under the shared folder", str(base))
    return root


# ----------------------------------------------------------------------------- loading


@lru_cache(maxsize=64)
def load_rig(file: str, shared_dir: str | None = None) -> RiggedCharacter:
    """The RiggedCharacter of a catalogue file (cached)."""
    return load_rigged(characters_dir(shared_dir) / file)


@dataclass
class PreparedCharacter:
    """A rigged character at the network's resolution.

    Attributes:
        file: catalogue path; group: its group's name.
        rig: the full-resolution RiggedCharacter.
        character: the network's Character (normalised rest, faces, labels = joint ids).
        network: the sfpt_warp.mesh NetworkMesh (maps to and from the file's kept vertices).
        kept: (N_kept,) file vertices used (static display meshes dropped).
    """

    file: str
    group: str
    rig: RiggedCharacter
    character: Character
    network: object
    kept: np.ndarray = field(repr=False)

    def posed(self, clip: str | int | Clip | None, time: float) -> np.ndarray:
        """The network's vertices in ``clip`` at ``time`` s: (M, 3) float32, rest-normalised."""
        return self.network.to_network(self.rig.pose(clip, time)[self.kept])


@lru_cache(maxsize=64)
def _prepare(file: str, shared_dir: str | None, max_faces: int) -> PreparedCharacter:
    from sfpt_warp.mesh.prepare import prepare_for_network

    rig = load_rig(file, shared_dir)
    kept = np.flatnonzero(rig.bound)
    if len(kept) == 0:
        raise InputError("no vertex follows a joint: not a rigged character", rig.path)
    new_index = np.full(rig.n_verts, -1, dtype=np.int64)
    new_index[kept] = np.arange(len(kept))
    faces = new_index[rig.faces]
    faces = faces[(faces >= 0).all(axis=1)]
    net = prepare_for_network((rig.rest[kept], faces), max_faces=max_faces)
    w = rig.weights()[kept][net.weld_first]  # (welded, J)
    labels = np.argmax(net.map_down.apply(w), axis=1).astype(np.int64)
    char = Character(name=file.rsplit(".", 1)[0], rest=np.asarray(net.vertices, np.float32),
                     faces=np.asarray(net.faces, np.int64), labels=labels, label_names=list(rig.joint_names))
    return PreparedCharacter(file, group_of(file).name, rig, char, net, kept)


def load_character(file: str, shared_dir: str | Path | None = None, max_faces: int = MAX_FACES) -> PreparedCharacter:
    """Load a catalogue character for the network (cached per file and face budget)."""
    if not any(file in g.files for g in GROUPS):
        raise InputError(f"{file!r} is not a character of the catalogue (see GROUPS)")
    return _prepare(file, None if shared_dir is None else str(shared_dir), max_faces)


def rest_characters(groups=None, shared_dir: str | Path | None = None, progress: bool = True) -> list[Character]:
    """Every character of ``groups`` at rest (the cycle loss's unpaired targets)."""
    from tqdm import tqdm

    files = all_files(groups)
    return [load_character(f, shared_dir).character
            for f in tqdm(files, desc="characters", disable=not progress or None)]


# ----------------------------------------------------------------------------- pairs


def _clip_for(pair: GtPair, prep: PreparedCharacter, name: str, shared_dir) -> Clip:
    """The clip ``name`` as it poses ``prep`` in ``pair`` (shared, like the rigs' own clips: not
    to be modified)."""
    if pair.clips_from is None:
        return prep.rig.clip(name)
    if pair.clips_from == prep.file:
        return load_rig(pair.clips_from, shared_dir).clip(name)
    return _copied_clip(pair.clips_from, prep.file, name, pair.match == "exact", shared_dir)


@lru_cache(maxsize=512)
def _copied_clip(from_file: str, to_file: str, name: str, exact: bool, shared_dir: str | None) -> Clip:
    """Clip ``name`` of ``from_file`` copied onto ``to_file`` by joint name (cached: a training
    source or the harness asks for the same (pair, clip) many times; ~6 ms each)."""
    source, target = load_rig(from_file, shared_dir), load_rig(to_file, shared_dir)
    scale = 1.0 if exact else None  # exact: identical skeletons, copy as is
    return retarget_clip(source.clip(name), source, target, translation_scale=scale)


def pair_clips(pair: GtPair, shared_dir: str | Path | None = None) -> list[str]:
    """Clip names that pose both characters of ``pair`` (sorted)."""
    sd = None if shared_dir is None else str(shared_dir)
    if pair.clips_from is not None:
        return sorted(load_rig(pair.clips_from, sd).clip_names)
    a, b = load_rig(pair.a, sd), load_rig(pair.b, sd)
    return sorted(set(a.clip_names) & set(b.clip_names))


def clip_time_range(pair: GtPair, clip: str, shared_dir: str | Path | None = None) -> tuple[float, float]:
    """(start, end) seconds of ``clip`` valid on both characters of ``pair``."""
    sd = None if shared_dir is None else str(shared_dir)
    files = [pair.clips_from] if pair.clips_from is not None else [pair.a, pair.b]
    clips = [load_rig(f, sd).clip(clip) for f in files]
    return max(c.start for c in clips), min(c.end for c in clips)


def pair_sample(pair: GtPair, clip: str, time: float, shared_dir: str | Path | None = None,
                swap: bool = False, max_faces: int = MAX_FACES) -> PairSample:
    """A paired sample: source = ``pair.a`` (``pair.b`` if ``swap``) posed by ``clip`` at ``time``
    seconds, target = the other in the same pose (ground truth); each normalised by its rest."""
    sd = None if shared_dir is None else str(shared_dir)
    src_file, tgt_file = (pair.b, pair.a) if swap else (pair.a, pair.b)
    src, tgt = load_character(src_file, sd, max_faces), load_character(tgt_file, sd, max_faces)
    src_posed = src.posed(_clip_for(pair, src, clip, sd), time)
    tgt_posed = tgt.posed(_clip_for(pair, tgt, clip, sd), time)
    meta = {"source": "characters", "group": src.group, "pair": (src_file, tgt_file), "match": pair.match,
            "clip": clip, "time": float(time), "clips_from": pair.clips_from or "own"}
    return PairSample(src.character, src_posed, tgt.character, tgt_posed, meta)


def character_counts(groups=None) -> dict[str, int]:
    """Numbers for the docs: characters, groups, pairs, paired characters, humanoids."""
    gs = GROUPS if groups is None else [get_group(g) if isinstance(g, str) else g for g in groups]
    paired = {f for g in gs for p in g.pairs for f in (p.a, p.b)}
    return {
        "groups": len(gs),
        "characters": sum(len(g.files) for g in gs),
        "humanoid_characters": sum(len(g.files) for g in gs if g.kind == "humanoid"),
        "gt_pairs": sum(len(g.pairs) for g in gs),
        "characters_in_gt_pairs": len(paired),
    }
