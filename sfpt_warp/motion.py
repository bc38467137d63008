"""Motion sequences: per-frame pose transfer, frames batched, and temporal smoothing of the parts.

``transfer_sequence`` prepares the source and the target once, predicts the target's skinning
weights and part centres once, runs the network on the posed source frames in batches (B =
frames, on the device), optionally refines each frame, smooths the K part transforms over time
and poses the target frame by frame.

Smoothing (``smooth_transforms``) acts on the part transforms, never on raw matrices or vertices:

- rotations: signs aligned frame to frame (``q`` and ``-q`` are one rotation), then a zero-phase
  Gaussian filter on the rotation manifold: each frame's rotation is moved by the Gaussian-
  weighted mean of the log maps of its neighbours relative to it,
  ``q'_t = q_t ⊗ exp(Σ_j g_j log(q_t⁻¹ ⊗ q_{t+j}))`` (one Karcher-mean step; exact for a
  constant angular velocity about a fixed axis);
- translations: the same Gaussian, component-wise.

Both ends are extended by odd reflection (``x_{-k} = 2 x_0 − x_k``; for rotations the geodesic
reflection ``q_{-k} = q_0 ⊗ q_k⁻¹ ⊗ q_0``), so a constant-velocity motion passes unchanged and the
first / last frames are not pulled inwards. ``sigma`` is in frames (0 = off).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch

from sfpt_warp.errors import InputError
from sfpt_warp.transfer import (MESH_OUTPUTS, PoseTransfer, TransferResult, _np, _save_mesh_output, _save_rigged)
from sfpt_warp.mesh import to_project_frame
from sfpt_warp.quaternions import align_quaternion_signs, quat_conj, quat_exp, quat_log, quat_mul

__all__ = [
    "gaussian_kernel",
    "smooth_rotations",
    "smooth_translations",
    "smooth_transforms",
    "SequenceResult",
    "transfer_sequence",
]


def gaussian_kernel(sigma: float) -> np.ndarray:
    """Normalised Gaussian taps g_j, j = -r..r with r = ceil(3 sigma) (sigma in frames, > 0)."""
    r = max(int(np.ceil(3.0 * sigma)), 1)
    j = np.arange(-r, r + 1, dtype=np.float64)
    g = np.exp(-0.5 * (j / sigma) ** 2)
    return g / g.sum()


def _check_sigma(sigma) -> float:
    try:
        s = float(sigma)
    except (TypeError, ValueError):
        raise InputError(f"smoothing sigma must be a number of frames >= 0, got {sigma!r}") from None
    if not np.isfinite(s) or s < 0:
        raise InputError(f"smoothing sigma must be a number of frames >= 0, got {sigma!r}")
    return s


def smooth_translations(t: np.ndarray, sigma: float) -> np.ndarray:
    """Zero-phase Gaussian filter of (T, ..., 3) translations over frames, ends odd-reflected."""
    x = np.asarray(t, dtype=np.float64)
    s = _check_sigma(sigma)
    if s == 0 or len(x) < 2:
        return x.copy()
    g = gaussian_kernel(s)
    r = len(g) // 2
    T = len(x)
    # odd reflection: x_{-k} = 2 x_0 - x_k, x_{T-1+k} = 2 x_{T-1} - x_{T-1-k}
    k = np.minimum(np.arange(r, 0, -1), T - 1)
    pad_l = 2.0 * x[0] - x[k]
    k = np.maximum(T - 1 - np.arange(1, r + 1), 0)
    pad_r = 2.0 * x[-1] - x[k]
    ext = np.concatenate([pad_l, x, pad_r])
    out = np.zeros_like(x)
    for j, gj in enumerate(g):
        out += gj * ext[j:j + T]
    return out


def smooth_rotations(q: np.ndarray, sigma: float) -> np.ndarray:
    """Zero-phase Gaussian filter of (T, ..., 4) unit quaternions (xyzw) on the rotation manifold.

    Returns unit quaternions, sign-aligned over time (module docstring for the formula).
    """
    q = align_quaternion_signs(np.asarray(q, dtype=np.float64))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    s = _check_sigma(sigma)
    T = len(q)
    if s == 0 or T < 2:
        return q
    g = gaussian_kernel(s)
    r = len(g) // 2
    # geodesic odd reflection about the end frames
    k = np.minimum(np.arange(r, 0, -1), T - 1)
    pad_l = quat_mul(quat_mul(q[0][None], quat_conj(q[k])), q[0][None])
    k = np.maximum(T - 1 - np.arange(1, r + 1), 0)
    pad_r = quat_mul(quat_mul(q[-1][None], quat_conj(q[k])), q[-1][None])
    ext = np.concatenate([pad_l, q, pad_r])
    inv = quat_conj(q)
    tangent = np.zeros(q.shape[:-1] + (3,))
    for j, gj in enumerate(g):
        tangent += gj * quat_log(quat_mul(inv, ext[j:j + T]))
    out = quat_mul(q, quat_exp(tangent))
    out /= np.linalg.norm(out, axis=-1, keepdims=True)
    return align_quaternion_signs(out)


def smooth_transforms(quats, translations, sigma: float):
    """Smooth T frames of K part transforms: quats (T, K, 4) xyzw, translations (T, K, 3).

    numpy or torch in, the same out (torch: device and dtype kept). ``sigma`` in frames; 0 = off.
    """
    is_t = isinstance(quats, torch.Tensor)
    q, t = _np(quats), _np(translations)
    if q.ndim < 2 or q.shape[-1] != 4 or t.shape[:-1] != q.shape[:-1] or t.shape[-1] != 3:
        raise InputError(f"smooth_transforms: quats (T, K, 4) and translations (T, K, 3) expected, "
                         f"got {q.shape} and {t.shape}")
    if not (np.isfinite(q).all() and np.isfinite(t).all()):
        raise InputError("smooth_transforms: transforms contain NaN or Inf")
    qs, ts = smooth_rotations(q, sigma), smooth_translations(t, sigma)
    if is_t:
        return (torch.as_tensor(qs, dtype=quats.dtype, device=quats.device),
                torch.as_tensor(ts, dtype=translations.dtype, device=translations.device))
    return qs, ts


# ----------------------------------------------------------------------------------------------
# Sequences


@dataclass
class SequenceResult:
    """T transferred frames on the target file's own vertices.

    Attributes:
        vertices: (T, N, 3) float64 posed target per frame (file order, axes, units).
        faces: (F, 3) the target's faces; rest_vertices: (N, 3) the target as read (file axes).
        weights: (N, K) float32 skinning weights on the file's vertices (predicted once).
        centres: (K, 3) part centres, network space (predicted once).
        quats: (T, K, 4) xyzw, translations: (T, K, 3): the part transforms used (smoothed when
            ``smooth`` > 0), network space; raw_quats, raw_translations: before smoothing.
        fps: frames per second (for the animated GLB); smooth: the Gaussian sigma (frames).
        up, front, norm_centre, norm_scale: the target file's axes and normalisation.
        warnings, timings: as in ``TransferResult``.
        cycle_errors: (T,) the cycle check's per-frame errors (% of the source's height) of the
            per-frame, unsmoothed transforms (``check=True``; ``sfpt_warp.cycle``), else None.
        target_mesh: the target ``Mesh`` as read (a ``.glb`` keeps a glTF target's look, as in
            ``TransferResult``).
    """

    vertices: np.ndarray
    faces: np.ndarray
    rest_vertices: np.ndarray
    weights: np.ndarray
    centres: np.ndarray
    quats: np.ndarray
    translations: np.ndarray
    raw_quats: np.ndarray
    raw_translations: np.ndarray
    fps: float
    smooth: float
    up: str
    front: str
    norm_centre: np.ndarray
    norm_scale: float
    warnings: list[str] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)
    refine_info: Any = None
    cycle_errors: np.ndarray | None = None
    target_mesh: Any = field(default=None, repr=False)
    _frame: Callable[[int], TransferResult] | None = field(default=None, repr=False)

    def __len__(self) -> int:
        return int(len(self.vertices))

    def frame(self, i: int) -> TransferResult:
        """Frame ``i`` as a ``TransferResult`` (its transforms: the smoothed ones)."""
        if not -len(self) <= i < len(self):
            raise InputError(f"frame {i} out of range for {len(self)} frames")
        return self._frame(i % len(self))

    def save(self, path, influences: int = 4, look: bool = True, refit="motion") -> list[Path]:
        """``.glb``: one animated rigged asset (T keyframes at ``fps``; with ``look`` a glTF
        target's materials, textures and texture coordinates or an OBJ's MTL materials, as
        ``TransferResult.save``; its
        skin and joint animation fitted to land on these meshes, ``refit`` as
        ``sfpt_warp.export.export_rigged_glb``);
        ``.obj`` / ``.ply`` / ``.off``: one file per frame, ``name_0000.obj`` ... beside ``path``
        (an OBJ target's to .obj: posed copies of its file, as ``TransferResult.save``).
        Returns the files."""
        path = Path(path)
        ext = path.suffix.lower()
        if ext == ".glb":
            _save_rigged(path, self, self.quats, self.translations, self.fps, influences,
                         node_pose="rest", look=look, refit=refit)
            return [path]
        if ext not in MESH_OUTPUTS:
            raise InputError(f"cannot write {ext or '(no extension)'!r}: use .glb or one of "
                             f"{', '.join(MESH_OUTPUTS)}", path)
        out = []
        for i, v in enumerate(self.vertices):
            p = path.with_name(f"{path.stem}_{i:04d}{ext}")
            _save_mesh_output(p, v, self, look, mtl_name=f"{path.stem}.mtl")  # one materials copy for the frames
            out.append(p)
        return out

    def preview(self, path, n_frames: int = 4, size: int = 240) -> Path:
        """PNG: the target at rest, then ``n_frames`` evenly spaced frames (the first, and from
        2 on the last, included), each as the posed source beside the transferred target; front
        and side views, the target coloured by part (``sfpt_warp.render``, no display needed);
        after the cycle check each source frame is coloured by its round trip, as in
        ``TransferResult.preview``."""
        from sfpt_warp.render import part_colors, render_views

        if int(n_frames) < 1:
            raise InputError(f"preview: n_frames must be at least 1, got {n_frames}")
        picks = np.unique(np.linspace(0, len(self) - 1, min(int(n_frames), len(self))).round().astype(int))
        col = part_colors(self.weights)
        meshes = [(to_project_frame(self.rest_vertices, self.up, self.front), self.faces, col, "target rest")]
        for i in picks:
            fr = self.frame(int(i))
            if fr.source_posed is not None:
                meshes.append(fr.source_view(f"source, frame {i}"))
            meshes.append((fr.project_vertices(), self.faces, col, f"result, frame {i}"))
        render_views(meshes, path, views=("front", "side"), size=size, same_scale=False)
        return Path(path)


def transfer_sequence(pt: PoseTransfer, source_rest, frames: Sequence, target, smooth=None,
                      refine: bool = False, fps: float = 30.0, up: str = "+y", front: str = "+z",
                      refine_steps: int = 300, check: bool = False) -> SequenceResult:
    """Transfer every frame of a source motion onto a target.

    Args:
        pt: a ``PoseTransfer`` (its ``batch_size`` frames go through the network at once).
        source_rest, target: meshes at rest (anything ``PoseTransfer.transfer`` takes).
        frames: T posed source frames (paths, meshes, (vertices, faces) pairs or (N_s, 3)
            arrays), each with the source rest's vertices in the same order.
        smooth: Gaussian sigma in frames for the part transforms (None / 0 = per-frame result).
        refine: refine each frame's transforms (``sfpt_warp.refine``), before smoothing.
        fps: frame rate of the sequence (kept for the animated GLB).
        check: run the cycle check on every frame (``SequenceResult.cycle_errors``), before
            smoothing; warns when it flags frames.
    Returns:
        SequenceResult.
    """
    if len(frames) == 0:
        raise InputError("transfer_sequence: no source frames given")
    if not (np.isfinite(fps) and fps > 0):
        raise InputError(f"fps must be a positive number, got {fps}")
    sigma = 0.0 if smooth is None else _check_sigma(smooth)
    src, tgt, proj, pred, timings = pt.run(source_rest, frames, target, refine, up, front, refine_steps, check)
    t3 = time.perf_counter()
    raw_q, raw_t = _np(pred.quats), _np(pred.translations)
    q, t = smooth_transforms(raw_q, raw_t, sigma) if sigma > 0 else (raw_q, raw_t)
    timings["smooth_s"] = time.perf_counter() - t3
    t4 = time.perf_counter()
    verts, _ = pt.pose(tgt, pred, q, t)
    W = np.asarray(tgt.net.values_to_file(_np(pred.weights, np.float32)), dtype=np.float32)
    timings["map_back_s"] = time.perf_counter() - t4
    warn = src.warnings + tgt.warnings

    def make_frame(i: int) -> TransferResult:
        return pt.result(proj[i], src, tgt, pred, i, quats=q[i], translations=t[i], warnings_=warn)

    return SequenceResult(
        vertices=verts, faces=tgt.mesh.faces.copy(),
        rest_vertices=tgt.mesh.to_file_frame(tgt.mesh.vertices), weights=W,
        centres=_np(pred.centres), quats=q, translations=t, raw_quats=raw_q, raw_translations=raw_t,
        fps=float(fps), smooth=sigma, up=tgt.net.up, front=tgt.net.front,
        norm_centre=np.asarray(tgt.net.norm.centre, np.float64), norm_scale=float(tgt.net.norm.scale),
        warnings=warn, timings=timings, refine_info=pred.refine_info, cycle_errors=pred.cycle_errors,
        target_mesh=tgt.mesh, _frame=make_frame)
