"""anny bodies: the model, body / stylisation / rest-pose sampling by seed, poses, labels, axes.

One anny configuration is used everywhere (one cache build, ~1 min and ~0.8 GB the first time,
20.9 MB of ``build_compact_model_data_*`` afterwards):
- rig ``cmu_mb`` (31 bones, CMU names: BVH motion maps onto it directly, 31 part labels);
- topology ``notoes_collapse10pc``: 1,229 vertices / 2,454 triangles, inside the network's
  ~1.2k–2.5k-vertex / ≤5k-face budget (``5pc`` has 615 vertices, too coarse for fingers and face;
  the full 13.7k mesh would need decimation and a map back);
- ``local_changes="default"`` (254 local targets) for shape variety beyond the phenotypes.

Poses use anny's ``local-ref`` parameterisation (see ``sfpt_warp.rig.retarget``): per bone a 4×4
delta ``D_c`` in world-aligned axes about the bone's head; the root's delta is its world pose.
Stylisation is a per-bone linear map ``S_c`` (3×3, rest axes) composed as
``D'_c = S_parent^-1 D_c S_c``, so each bone's own geometry is scaled (``A'_c = A_c S_c``) while its
children follow its scaled end but are not sheared by it.

anny's world is Z up, −Y front, +X = the character's left, metres; ``anny_to_network`` converts to
the project's +Y up, +Z front.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field

import numpy as np
import torch

from sfpt_warp.atomic import atomic_path
from sfpt_warp.errors import InputError

ANNY_RIG = "cmu_mb"
ANNY_TOPOLOGY = "notoes_collapse10pc"
ANNY_LOCAL_CHANGES = "default"

# anny (x, y, z) with Z up and −Y front → network (x, z, −y): +Y up, +Z front, +X left.
ANNY_TO_NETWORK = np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])

FINGER_BONES = {"LThumb": "LeftHand", "LeftFingerBase": "LeftHand", "LeftHandFinger1": "LeftHand",
                "RThumb": "RightHand", "RightFingerBase": "RightHand", "RightHandFinger1": "RightHand"}

_MODELS: dict = {}


def load_anny(device: str | torch.device = "cpu", dtype: torch.dtype = torch.float32,
              cache_dir: str | os.PathLike | None = None, skinning: str | None = None):
    """The anny model of this project's configuration, cached per (device, dtype, skinning).

    Args:
        device: torch device; anny's default "warp_lbs" skinning launches Warp on the tensors'
            device. Pass ``skinning="lbs"`` (or set ``$SFPT_ANNY_SKINNING=lbs``) for anny's
            plain-torch skinning (no Warp: e.g. CPU data workers where Warp has no CPU backend).
        dtype: float32 (default) or float64.
        cache_dir: anny cache folder (else ``$ANNY_CACHE_DIR``, else ``~/.cache/anny``). A folder
            holding only the ``v*/build_compact_model_data_*.safetensors`` file of this
            configuration is enough (e.g. on a machine without network).
    """
    import anny
    import anny.paths

    if cache_dir is not None:
        anny.paths.set_anny_cache_path(cache_dir)
    skinning = skinning or os.environ.get("SFPT_ANNY_SKINNING") or None
    key = (str(torch.device(device)), dtype, skinning, str(anny.paths.get_anny_cache_path()))
    if key not in _MODELS:
        model = anny.Anny(rig=ANNY_RIG, topology=ANNY_TOPOLOGY, local_changes=ANNY_LOCAL_CHANGES,
                          skinning_method=skinning)
        _MODELS[key] = model.to(device=device, dtype=dtype).eval()
    return _MODELS[key]


def compact_cache_file(cache_dir: str | os.PathLike | None = None):
    """Path of this configuration's ``build_compact_model_data_*.safetensors`` in anny's cache
    (``cache_dir`` or anny's current one), computed as anny's cache builder names it. It may not
    exist yet (``load_anny`` builds it)."""
    import hashlib
    import json
    from pathlib import Path

    import anny.models
    import anny.paths
    from anny.models.model_data import CURRENT_DATA_VERSION, RigConfig, TopologyConfig, _get_builder_metadata

    meta = _get_builder_metadata(
        anny.models.build_compact_model_data.__wrapped__, rig=RigConfig.from_string(ANNY_RIG),
        topology=TopologyConfig.from_string(ANNY_TOPOLOGY), local_changes=ANNY_LOCAL_CHANGES,
        facial_actions="none", phenotypes="default", rank=None)
    digest = hashlib.sha256(json.dumps(meta, sort_keys=True).encode()).hexdigest()[:32]
    root = Path(cache_dir) if cache_dir is not None else Path(anny.paths.get_anny_cache_path())
    return root / f"v{CURRENT_DATA_VERSION}" / f"build_compact_model_data_{digest}.safetensors"


def export_compact_cache(dst: str | os.PathLike) -> int:
    """Copy only this configuration's compact model file into ``dst`` (a folder to use as
    ``ANNY_CACHE_DIR`` elsewhere, e.g. on a machine without network); builds it first if needed.
    Returns its size in bytes."""
    import shutil
    from pathlib import Path

    src = compact_cache_file()
    if not src.exists():
        load_anny()
    out = compact_cache_file(dst)
    with atomic_path(out) as tmp:
        shutil.copyfile(src, tmp)
    return Path(out).stat().st_size


# ---------------------------------------------------------------------------------------------
# body parameters

@dataclass
class BodyParams:
    """One sampled body: shape, stylisation and rest pose (all deterministic from ``seed``).

    Attributes:
        seed: the seed it was drawn from.
        phenotype: (6,) gender, age, muscle, weight, height, proportions (anny's order; age in
            [-1/3, 1] = newborn → old, the others in [0, 1]).
        local_changes: (L,) anny local targets in [-1, 1] (mostly 0).
        head_scale: isotropic scale of the head bone (1 = none).
        arm_length, leg_length, torso_length: scale along the bones (arms: upper + fore arm,
            legs: thigh + shin, torso: lower back + spine + chest).
        limb_thickness: scale across arms and legs.
        arm_raise: rest arms, 0 = anny's A-pose, 1 = T-pose (horizontal), in between or slightly
            beyond.
        elbow_straighten: 0 = anny's bent rest elbows, 1 = straight.
        leg_spread: rest thigh abduction (radians, + = feet apart).
        stylized: whether stylisation was drawn (the scales are 1 otherwise).
    """

    seed: int
    phenotype: np.ndarray
    local_changes: np.ndarray
    head_scale: float = 1.0
    arm_length: float = 1.0
    leg_length: float = 1.0
    torso_length: float = 1.0
    limb_thickness: float = 1.0
    arm_raise: float = 0.0
    elbow_straighten: float = 0.0
    leg_spread: float = 0.0
    stylized: bool = False
    meta: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        """Plain numbers (for meta / logs)."""
        d = {k: getattr(self, k) for k in ("seed", "head_scale", "arm_length", "leg_length",
                                             "torso_length", "limb_thickness", "arm_raise",
                                             "elbow_straighten", "leg_spread", "stylized")}
        d["phenotype"] = [float(x) for x in self.phenotype]
        return d


def _log_uniform(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(np.exp(rng.uniform(np.log(lo), np.log(hi))))


def sample_body(seed: int, n_local_changes: int = 254, stylize: float = 0.0,
                rest_variation: bool = True) -> BodyParams:
    """Draw a body from ``seed`` (same seed → same body).

    Args:
        seed: any int ≥ 0; splits give disjoint seed sets to train / validation / test.
        n_local_changes: number of anny local targets (254 for ``local_changes="default"``).
        stylize: probability of cartoon proportions: head ×0.8–2.5, arms and legs ×0.6–1.6 along
            their length, torso ×0.8–1.3, limbs ×0.8–1.4 across (each factor log-uniform, each
            group drawn with probability 0.7).
        rest_variation: draw the rest pose (A-pose … T-pose, elbows, legs apart); else anny's A-pose.
    """
    if seed < 0:
        raise InputError(f"body seed must be >= 0, got {seed}")
    rng = np.random.default_rng([int(seed), 0x5F17])
    gender = rng.uniform(0, 1)
    # 30 % over the whole age range (newborn .. old), 70 % teenager .. old
    age = rng.uniform(-1 / 3, 1) if rng.uniform() < 0.3 else rng.uniform(0.4, 1)
    muscle, weight, height, proportions = rng.uniform(0, 1, size=4)
    phenotype = np.array([gender, age, muscle, weight, height, proportions], dtype=np.float64)
    local = np.zeros(n_local_changes)
    active = rng.uniform(size=n_local_changes) < 0.15
    local[active] = np.clip(rng.normal(0, 0.45, size=int(active.sum())), -1, 1)
    b = BodyParams(seed=int(seed), phenotype=phenotype, local_changes=local)
    style_draw = rng.uniform()
    style = rng.uniform(size=5) < 0.7
    factors = [_log_uniform(rng, 0.8, 2.5), _log_uniform(rng, 0.6, 1.6), _log_uniform(rng, 0.6, 1.6),
               _log_uniform(rng, 0.8, 1.3), _log_uniform(rng, 0.8, 1.4)]
    if style_draw < stylize:
        b.stylized = True
        b.head_scale, b.arm_length, b.leg_length, b.torso_length, b.limb_thickness = (
            f if s else 1.0 for f, s in zip(factors, style))
    rest = (rng.uniform(-0.25, 1.1), rng.uniform(0, 1) ** 2, np.deg2rad(rng.uniform(-3, 20)))
    if rest_variation:
        b.arm_raise, b.elbow_straighten, b.leg_spread = (float(x) for x in rest)
    return b


def sample_bodies(seeds, **kwargs) -> list[BodyParams]:
    """``sample_body`` for each seed in ``seeds`` (an iterable of ints)."""
    return [sample_body(int(s), **kwargs) for s in seeds]


# ---------------------------------------------------------------------------------------------
# rotations / matrices (torch, batched)

def _unit(v: torch.Tensor) -> torch.Tensor:
    return v / v.norm(dim=-1, keepdim=True).clamp_min(1e-12)


def rotate_towards(u: torch.Tensor, target: torch.Tensor, fraction: torch.Tensor) -> torch.Tensor:
    """Rotation (..., 3, 3) about ``u × target`` by ``fraction`` × the angle between them."""
    axis = torch.linalg.cross(u, target)
    s = axis.norm(dim=-1)
    angle = torch.atan2(s, (u * target).sum(-1)) * fraction
    return axis_angle(_unit(axis), angle)


def axis_angle(axis: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """Rodrigues: unit axis (..., 3), angle (...) radians → (..., 3, 3)."""
    x, y, z = axis.unbind(-1)
    zero = torch.zeros_like(x)
    K = torch.stack([torch.stack([zero, -z, y], -1), torch.stack([z, zero, -x], -1),
                     torch.stack([-y, x, zero], -1)], -2)
    s, c = torch.sin(angle)[..., None, None], torch.cos(angle)[..., None, None]
    eye = torch.eye(3, dtype=axis.dtype, device=axis.device)
    return eye + s * K + (1 - c) * (K @ K)


def _bone(model, name: str) -> int:
    return model.bone_labels.index(name)


def rest_pose_rotations(bodies: list[BodyParams], heads: torch.Tensor, tails: torch.Tensor,
                        model) -> torch.Tensor:
    """(B, J, 3, 3) local-ref rotations taking anny's A-pose to each body's rest pose.

    Args:
        heads, tails: (B, J, 3) A-pose bone heads / tails (anny world).
    """
    B, J = heads.shape[:2]
    dev, dt = heads.device, heads.dtype
    R = torch.eye(3, dtype=dt, device=dev).repeat(B, J, 1, 1)
    u = _unit(tails - heads)
    raise_ = torch.tensor([b.arm_raise for b in bodies], dtype=dt, device=dev)
    elbow = torch.tensor([b.elbow_straighten for b in bodies], dtype=dt, device=dev)
    spread = torch.tensor([b.leg_spread for b in bodies], dtype=dt, device=dev)
    for side, sign in (("Left", 1.0), ("Right", -1.0)):
        lateral = torch.tensor([sign, 0.0, 0.0], dtype=dt, device=dev).expand(B, 3)
        arm, fore, thigh = _bone(model, f"{side}Arm"), _bone(model, f"{side}ForeArm"), _bone(model, f"{side}UpLeg")
        R[:, arm] = rotate_towards(u[:, arm], lateral, raise_)
        R[:, fore] = rotate_towards(u[:, fore], u[:, arm], elbow)
        # thigh abduction: rotate about the front axis, feet outwards
        angle = torch.atan2(torch.linalg.cross(u[:, thigh], lateral).norm(dim=-1), (u[:, thigh] * lateral).sum(-1))
        R[:, thigh] = rotate_towards(u[:, thigh], lateral, spread / angle)
    return R


def style_scales(bodies: list[BodyParams], heads: torch.Tensor, tails: torch.Tensor, model) -> torch.Tensor:
    """(B, J, 3, 3) per-bone stylisation maps S_c in rest axes (identity where unscaled).

    Along-bone scale s and cross scale t: ``S = t I + (s − t) u uᵀ`` with u the rest bone direction;
    the head is scaled isotropically.
    """
    B, J = heads.shape[:2]
    dev, dt = heads.device, heads.dtype
    eye = torch.eye(3, dtype=dt, device=dev)
    S = eye.repeat(B, J, 1, 1)
    u = _unit(tails - heads)

    def col(attr):
        return torch.tensor([getattr(b, attr) for b in bodies], dtype=dt, device=dev)[:, None, None]

    head, arm, leg, torso, thick = (col(a) for a in ("head_scale", "arm_length", "leg_length",
                                                     "torso_length", "limb_thickness"))
    S[:, _bone(model, "Head")] = head * eye
    groups = [(["LeftArm", "LeftForeArm", "RightArm", "RightForeArm"], arm, thick),
              (["LeftUpLeg", "LeftLeg", "RightUpLeg", "RightLeg"], leg, thick),
              (["LowerBack", "Spine", "Spine1"], torso, torch.ones_like(torso))]
    for names, s, t in groups:
        for n in names:
            c = _bone(model, n)
            uu = u[:, c, :, None] * u[:, c, None, :]
            S[:, c] = t * eye + (s - t) * uu
    return S


def compose_pose(rotations: torch.Tensor, scales: torch.Tensor, root_translation: torch.Tensor,
                 parents) -> torch.Tensor:
    """anny local-ref pose parameters (B, J, 4, 4) from rotations, stylisation and root position.

    ``D'_c = S_parent^-1 D_c S_c`` (root: ``D_0 S_0``), translation of the root = its world head
    position (anny world, metres), others 0.

    Args:
        rotations: (B, J, 3, 3) local-ref rotations D_c.
        scales: (B, J, 3, 3) per-bone stylisation maps S_c (identity = none).
        root_translation: (B, 3).
        parents: (J,) parent indices, root -1.
    """
    B, J = rotations.shape[:2]
    par = torch.as_tensor([max(int(p), 0) for p in parents], device=rotations.device)
    S_inv = torch.linalg.inv(scales)
    lin = S_inv[:, par] @ rotations @ scales
    is_root = torch.as_tensor([int(p) < 0 for p in parents], device=rotations.device)
    lin[:, is_root] = (rotations @ scales)[:, is_root]
    P = torch.zeros(B, J, 4, 4, dtype=rotations.dtype, device=rotations.device)
    P[..., :3, :3] = lin
    P[..., 3, 3] = 1.0
    P[:, 0, :3, 3] = root_translation
    return P


def body_inputs(bodies: list[BodyParams], model) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, 6) phenotype and (B, L) local-change tensors on the model's device / dtype."""
    ph = torch.as_tensor(np.stack([b.phenotype for b in bodies]), dtype=model.dtype, device=model.device)
    lc = torch.as_tensor(np.stack([b.local_changes for b in bodies]), dtype=model.dtype, device=model.device)
    if lc.shape[1] != len(model.local_change_labels):
        raise InputError(f"bodies have {lc.shape[1]} local changes, the model {len(model.local_change_labels)}")
    return ph, lc


def rest_models(bodies: list[BodyParams], model) -> dict[str, torch.Tensor]:
    """anny's A-pose rest model per body (no skinning): rest_vertices (B, N, 3), rest_bone_heads /
    rest_bone_tails (B, J, 3), rest_bone_poses (B, J, 4, 4), anny world."""
    ph, lc = body_inputs(bodies, model)
    empty = torch.zeros(len(bodies), 0, dtype=model.dtype, device=model.device)
    coeffs = model._get_phenotype_blendshape_coefficients(ph, lc, empty)
    return model.get_rest_model(coeffs)


def skin(model, rest: dict[str, torch.Tensor], pose: torch.Tensor, body_index: torch.Tensor | None = None):
    """Posed vertices (M, N, 3) and bone poses (M, J, 4, 4) for local-ref poses (M, J, 4, 4).

    ``body_index`` (M,) picks the rest body of each pose (default: pose m on body m); all M meshes
    go through one forward-kinematics call and one skinning launch.
    """
    if body_index is None:
        body_index = torch.arange(pose.shape[0], device=pose.device)
    rest_poses = rest["rest_bone_poses"][body_index]
    transforms, bone_poses = model.get_bone_transforms(pose, rest_poses, pose_parameterization="local-ref")
    verts = model.get_skinned_vertices(rest["rest_vertices"][body_index], transforms)
    return verts, bone_poses


def part_labels(model, merge_fingers: bool = True) -> tuple[np.ndarray, list[str]]:
    """(N,) int64 ground-truth part per vertex = the bone of largest skinning weight, and the bone
    names (label id = index in ``model.bone_labels``); fingers / thumbs merged into the hands."""
    w = model.vertex_bone_weights.detach().cpu()
    idx = model.vertex_bone_indices.detach().cpu()
    labels = idx[torch.arange(len(idx)), w.argmax(1)].numpy().astype(np.int64)
    names = list(model.bone_labels)
    if merge_fingers:
        remap = np.arange(len(names))
        for finger, hand in FINGER_BONES.items():
            remap[names.index(finger)] = names.index(hand)
        labels = remap[labels]
    return labels, names


def anny_to_network(v: torch.Tensor | np.ndarray):
    """Positions (..., 3) from anny's world (Z up, −Y front) to +Y up, +Z front (x, z, −y)."""
    if isinstance(v, np.ndarray):
        return v @ ANNY_TO_NETWORK.T
    return v @ torch.as_tensor(ANNY_TO_NETWORK.T, dtype=v.dtype, device=v.device)


def normalisation(rest: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Bounding-box centre (B, 1, 3) and height (Y extent, (B, 1, 1)) of rest meshes (B, N, 3)
    in network axes; normalised = (v − centre) / height."""
    lo, hi = rest.amin(1, keepdim=True), rest.amax(1, keepdim=True)
    return 0.5 * (lo + hi), (hi - lo)[..., 1:2]
