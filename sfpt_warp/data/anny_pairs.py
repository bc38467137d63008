"""Paired human data: two anny bodies in the same retargeted mocap pose, as ``PairSample``s.

A sample = source body (rest + posed), target body (rest + the same pose as ground truth), both in
network space (+Y up, +Z front, each normalised by its own rest: bounding-box centre at 0, height 1;
the posed mesh uses its rest's centre and height). "The same pose" = the same local-ref rotations of
every bone from the anny A-pose (so the same world bone directions whatever the rest pose and the
stylisation), the root at the same height in units of each body's leg length. Rest poses vary (A- to
T-pose, elbows, legs apart) and are themselves poses applied to the A-pose.

Generation is batched: the rest models of all bodies in one call, then every rest and posed mesh of
a batch in one forward-kinematics call and one skinning launch, on the model's device.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch

from sfpt_warp.data import anny_bodies as ab
from sfpt_warp.data.motion_bank import MotionBank
from sfpt_warp.data.sample import Character, PairSample
from sfpt_warp.errors import InputError


@dataclass
class PoseRef:
    """A frame of a clip of the bank."""

    clip: str
    frame: int


def leg_lengths(rest: dict[str, torch.Tensor], bodies: list[ab.BodyParams], model) -> torch.Tensor:
    """(B,) thigh + shin length (metres) of each A-pose body, stylisation included."""
    h, t = rest["rest_bone_heads"], rest["rest_bone_tails"]
    total = 0.0
    for side in ("Left", "Right"):
        for bone in (f"{side}UpLeg", f"{side}Leg"):
            c = model.bone_labels.index(bone)
            total = total + (t[:, c] - h[:, c]).norm(dim=-1)
    scale = torch.tensor([b.leg_length for b in bodies], dtype=h.dtype, device=h.device)
    return 0.5 * total * scale


def pose_parameters(bodies: list[ab.BodyParams], rotations: torch.Tensor, root: torch.Tensor | None,
                    rest: dict[str, torch.Tensor], model, root_motion: bool = False) -> torch.Tensor:
    """anny local-ref pose parameters (B, J, 4, 4) of each body in a pose.

    Args:
        bodies: B bodies (their stylisation is composed in).
        rotations: (B, J, 3, 3) local-ref rotations (a motion frame), or the bodies' rest-pose
            rotations (``anny_bodies.rest_pose_rotations``).
        root: (B, 4) root height + horizontal offset in leg lengths (motion bank), or None for
            the rest position.
        rest: ``anny_bodies.rest_models(bodies, model)``.
        root_motion: keep the clip's horizontal hip displacement (else the hips stay above their
            rest position).
    """
    heads, tails = rest["rest_bone_heads"], rest["rest_bone_tails"]
    translation = heads[:, 0].clone()
    if root is not None:
        L = leg_lengths(rest, bodies, model)[:, None]
        translation[:, 2] += L[:, 0] * root[:, 0]
        if root_motion:
            translation[:, :2] += L * root[:, 1:3]
    scales = ab.style_scales(bodies, heads, tails, model)
    return ab.compose_pose(rotations.to(heads), scales, translation, model.bone_parents)


class AnnyPairSampler:
    """Samples ``PairSample``s of anny bodies posed with a motion bank.

    Args:
        bank: retargeted motion (``MotionBank.load`` / ``from_bvh``).
        body_seeds: the seeds bodies are drawn from (a split's share), each body stylized with
            probability ``stylize``; source and target of a pair are two different bodies.
        stylized_seeds: optional second pool (a split's stylized range): bodies drawn from it are
            always stylized; each character of a pair comes from it with probability
            ``stylized_fraction``.
        clips: clip names to draw poses from (a split's share); default all of the bank.
        stylize: probability that a body has cartoon proportions (``anny_bodies.sample_body``).
        rest_variation: vary rest poses (A- to T-pose ...); else every rest is anny's A-pose.
        paired: give the target's posed ground truth (else ``tgt_posed`` is None: cycle-loss data).
        root_motion: keep the clips' horizontal root motion.
        merge_fingers: part labels with fingers merged into hands.
        device: torch device of the anny model (CPU or CUDA).
        model: an anny model (default ``load_anny(device)``).
        seed: seed of the sampler's own random stream (which bodies, clips, frames).
    """

    def __init__(self, bank: MotionBank, body_seeds: Sequence[int], clips: Sequence[str] | None = None,
                 stylize: float = 0.5, stylized_seeds: Sequence[int] | None = None,
                 stylized_fraction: float = 0.5, rest_variation: bool = True, paired: bool = True,
                 root_motion: bool = False, merge_fingers: bool = True, device: str = "cpu",
                 model=None, seed: int = 0):
        self.model = model if model is not None else ab.load_anny(device)
        if list(bank.bone_names) != list(self.model.bone_labels):
            raise InputError("motion bank bones differ from the anny model's (rebuild the bank)")
        self.bank = bank if clips is None else bank.subset(clips)
        if len(self.bank) == 0:
            raise InputError("no motion clips to sample from")
        self.body_seeds = np.asarray(list(body_seeds), dtype=np.int64)
        if len(self.body_seeds) < 2:
            raise InputError("need at least two body seeds (source and target differ)")
        self.stylized_seeds = np.asarray([] if stylized_seeds is None else list(stylized_seeds), dtype=np.int64)
        self.stylized_fraction = stylized_fraction if len(self.stylized_seeds) else 0.0
        self.stylize, self.rest_variation, self.paired = stylize, rest_variation, paired
        self.root_motion = root_motion
        self.rng = np.random.default_rng(seed)
        labels, self.label_names = ab.part_labels(self.model, merge_fingers)
        self.labels = labels
        self.faces = self.model.faces.detach().cpu().numpy().astype(np.int64)
        self.faces.setflags(write=False)   # shared by every Character
        self._n_local = len(self.model.local_change_labels)
        frames = np.array([c.n_frames for c in self.bank.clips], dtype=np.float64)
        self._clip_p = frames / frames.sum()   # frames uniform over the bank

    # -------------------------------------------------------------------------------------------
    def _draw_body(self, avoid=None):
        while True:
            if self.rng.uniform() < self.stylized_fraction:
                body = self.bodies([int(self.rng.choice(self.stylized_seeds))], stylize=1.0)[0]
            else:
                body = self.bodies([int(self.rng.choice(self.body_seeds))])[0]
            if avoid is None or (body.seed, body.stylized) != (avoid.seed, avoid.stylized):
                return body

    def draw(self, n: int) -> tuple[list[ab.BodyParams], list[ab.BodyParams], list[PoseRef]]:
        """n (source body, target body, pose) triples from the sampler's stream."""
        src, tgt, poses = [], [], []
        for _ in range(n):
            src.append(self._draw_body())
            tgt.append(self._draw_body(avoid=src[-1]))
            clip = self.bank.clips[self.rng.choice(len(self.bank), p=self._clip_p)]
            poses.append(PoseRef(clip.name, int(self.rng.integers(clip.n_frames))))
        return src, tgt, poses

    def sample(self, n: int) -> list[PairSample]:
        """n random pairs (one batched generation)."""
        return self.generate(*self.draw(n))

    def bodies(self, seeds: Sequence, stylize: float | None = None) -> list[ab.BodyParams]:
        """Bodies for int seeds (stylized with probability ``stylize``, default the sampler's);
        ``BodyParams`` entries are kept as they are."""
        p = self.stylize if stylize is None else stylize
        return [s if isinstance(s, ab.BodyParams) else
                ab.sample_body(int(s), n_local_changes=self._n_local, stylize=p,
                               rest_variation=self.rest_variation) for s in seeds]

    def motion(self, poses: Sequence[PoseRef]) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, J, 3, 3) rotations and (B, 4) root of the given frames."""
        rot = torch.stack([self.bank.clip(p.clip).rotations[p.frame] for p in poses])
        root = torch.stack([self.bank.clip(p.clip).root[p.frame] for p in poses])
        return rot, root

    @torch.no_grad()
    def meshes(self, bodies: list[ab.BodyParams], poses: Sequence[PoseRef]):
        """Rest and posed vertices (B, N, 3) each, network space, normalised by the rest; plus the
        anny outputs used (pose parameters, bone poses) for checks."""
        model = self.model
        B = len(bodies)
        rest = ab.rest_models(bodies, model)
        rest_rot = ab.rest_pose_rotations(bodies, rest["rest_bone_heads"], rest["rest_bone_tails"], model)
        rot, root = self.motion(poses)
        p_rest = pose_parameters(bodies, rest_rot, None, rest, model)
        p_pose = pose_parameters(bodies, rot.to(model.device), root.to(model.device), rest, model,
                                 self.root_motion)
        idx = torch.arange(B, device=model.device)
        verts, bone_poses = ab.skin(model, rest, torch.cat([p_rest, p_pose]), torch.cat([idx, idx]))
        verts = ab.anny_to_network(verts)
        v_rest, v_pose = verts[:B], verts[B:]
        centre, height = ab.normalisation(v_rest)
        v_rest = (v_rest - centre) / height
        v_pose = (v_pose - centre) / height
        return v_rest, v_pose, {"pose": p_pose, "bone_poses": bone_poses[B:], "rest": rest}

    def generate(self, src_seeds: Sequence, tgt_seeds: Sequence,
                 poses: Sequence[PoseRef]) -> list[PairSample]:
        """Pairs for explicit (source, target, pose) lists (deterministic); sources and targets
        are int seeds (see ``bodies``) or ``BodyParams``."""
        if not (len(src_seeds) == len(tgt_seeds) == len(poses)):
            raise InputError("src_seeds, tgt_seeds and poses must have the same length")
        bodies = self.bodies(list(src_seeds) + list(tgt_seeds))
        v_rest, v_pose, _ = self.meshes(bodies, list(poses) * 2)
        v_rest = v_rest.float().cpu().numpy()
        v_pose = v_pose.float().cpu().numpy()
        n = len(poses)
        out = []
        for i in range(n):
            s, t = bodies[i], bodies[n + i]
            out.append(PairSample(
                src=self._character(s, v_rest[i]), src_posed=v_pose[i],
                tgt=self._character(t, v_rest[n + i]), tgt_posed=v_pose[n + i] if self.paired else None,
                meta={"group": "anny", "clip": poses[i].clip, "frame": poses[i].frame,
                      "src_body": s.as_dict(), "tgt_body": t.as_dict()},
            ))
        return out

    def _character(self, body: ab.BodyParams, rest: np.ndarray) -> Character:
        name = f"anny/{'stylized/' if body.stylized else ''}{body.seed}"
        return Character(name=name, rest=rest, faces=self.faces,
                         labels=self.labels.copy(), label_names=list(self.label_names))
