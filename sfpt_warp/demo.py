"""``sfpt demo``: pose the bundled characters with the bundled weights (offline, CPU by default).

The bundled characters (``sfpt_warp/assets``, made by ``benchmarks/make_demo_assets.py`` from the
anny body model) are a source body at rest and in a few poses, and target bodies of contrasting
shapes at their own rest. For every target the demo

1. transfers every pose of the source onto it (``sfpt_warp.motion.transfer_sequence``: the target's
   weights and part centres once, the poses as one batch of frames; optionally refined);
2. writes one OBJ per pose (``<target>_<pose>.obj``: the target's vertices in its file order,
   +Y up, +Z front, metres) and one rigged animated GLB (``<target>_animated.glb``: one keyframe
   per pose, one second apart);
3. measures sanity numbers: the mean relative edge-length change vs the target's rest (a good
   transfer bends at joints, it does not stretch: a few %), and, since the bundled targets also
   come with their anny ground truth (the same joint rotations as the source), PMD to it next to
   the "leave it at rest" baseline (% of the target's height).

Then a preview (``preview.png``: a row per pose, a column per character, targets coloured by
their predicted parts) and ``summary.json`` (every number printed) are written.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sfpt_warp.atomic import atomic_path, write_atomic
from sfpt_warp.errors import InputError

__all__ = ["ASSETS_DIR", "DemoAssets", "DemoReport", "load_assets", "render_preview", "run_demo"]

ASSETS_DIR = Path(__file__).resolve().parent / "assets"
"""The bundled demo characters (``characters.json`` lists them)."""

POSE_VIEWS = {"lunge": "side"}
"""Preview view per pose (default "front"): a step reads best from the side."""

GLB_FPS = 1.0
"""Keyframes per second of the demo's animated GLBs (one pose per second)."""


@dataclass
class DemoAssets:
    """The bundled characters: file paths and ground truth.

    Attributes:
        folder: the assets folder.
        source_rest: path of the source at rest.
        poses: pose name -> path of the source in that pose (same vertices as ``source_rest``).
        targets: target name -> path of the target at rest.
        ground_truth: (target, pose) -> (N_t, 3) float32 the target posed with the source's joint
            rotations (project frame, metres, the target file's vertex order).
        info: ``characters.json`` (bodies, pose definitions, provenance).
    """

    folder: Path
    source_rest: Path
    poses: dict[str, Path]
    targets: dict[str, Path]
    ground_truth: dict[tuple[str, str], np.ndarray]
    info: dict


def load_assets(folder=None) -> DemoAssets:
    """Read the bundled characters' index (``characters.json``) and ground truth.

    Args:
        folder: the assets folder (default: ``ASSETS_DIR``, shipped with the package).
    Raises:
        InputError: a missing or broken file (the message names it).
    """
    folder = Path(ASSETS_DIR if folder is None else folder)
    index = folder / "characters.json"
    if not index.is_file():
        raise InputError("the demo characters are missing (reinstall sfpt-warp, or run "
                         "benchmarks/make_demo_assets.py --out FOLDER)", index)
    try:
        info = json.loads(index.read_text())
        source = folder / info["source"]["file"]
        poses = {p: folder / d["file"] for p, d in info["poses"].items()}
        targets = {t: folder / d["file"] for t, d in info["targets"].items()}
    except (ValueError, KeyError, TypeError) as e:
        raise InputError(f"not a demo characters index ({type(e).__name__}: {e})", index) from None
    for p in [source, *poses.values(), *targets.values()]:
        if not p.is_file():
            raise InputError("demo character file missing (listed in characters.json)", p)
    gt = {}
    gt_file = folder / "ground_truth.safetensors"
    if gt_file.is_file():
        from safetensors.numpy import load_file

        try:
            arrays = load_file(str(gt_file))
        except Exception as e:  # safetensors raises its own error types
            raise InputError(f"unreadable ground truth ({e})", gt_file) from None
        gt = {tuple(k.split("/", 1)): v for k, v in arrays.items()}
    return DemoAssets(folder, source, poses, targets, gt, info)


@dataclass
class DemoReport:
    """What ``run_demo`` did.

    Attributes:
        out_dir: the output folder.
        files: every file written, in order.
        meshes: (target, pose) -> path of the transferred OBJ.
        glbs: target -> path of the animated GLB.
        preview: path of the PNG.
        edge_change: (target, pose) -> mean relative edge-length change vs the target's rest, %.
        pmd: (target, pose) -> PMD of the transfer to the ground truth, % of the target's height.
        pmd_rest: (target, pose) -> PMD of the unposed target (baseline), same units.
        edge_change_gt: (target, pose) -> the ground truth's edge-length change, % (reference).
        cycle: (target, pose) -> the cycle check's score (% of the source's height; no ground
            truth used: ``sfpt_warp.cycle``), above 2 = flagged as likely unreliable.
        timings: seconds: "load" (model + weights), "transfer" (per target, dict), "write",
            "preview", "total".
        device: the torch device used; refine: whether refinement ran.
    """

    out_dir: Path
    files: list[Path] = field(default_factory=list)
    meshes: dict = field(default_factory=dict)
    glbs: dict = field(default_factory=dict)
    preview: Path | None = None
    edge_change: dict = field(default_factory=dict)
    pmd: dict = field(default_factory=dict)
    pmd_rest: dict = field(default_factory=dict)
    edge_change_gt: dict = field(default_factory=dict)
    cycle: dict = field(default_factory=dict)
    timings: dict = field(default_factory=dict)
    device: str = "cpu"
    refine: bool = False

    def as_dict(self) -> dict:
        """JSON-ready numbers and relative file names."""
        def keyed(d):
            return {f"{t}/{p}": round(float(v), 4) for (t, p), v in d.items()}

        return {"device": self.device, "refine": self.refine,
                "files": [p.name for p in self.files],
                "edge_length_change_pct": keyed(self.edge_change),
                "edge_length_change_ground_truth_pct": keyed(self.edge_change_gt),
                "pmd_pct_height": keyed(self.pmd), "pmd_rest_baseline_pct_height": keyed(self.pmd_rest),
                "cycle_error_pct_source_height": keyed(self.cycle),
                "timings_s": {k: (round(v, 3) if not isinstance(v, dict) else
                                  {a: round(b, 3) for a, b in v.items()})
                              for k, v in self.timings.items()}}


def _say(msg: str, verbose: bool) -> None:
    if verbose:
        print(f"sfpt demo: {msg}", flush=True)


def _save(path: Path, project_vertices: np.ndarray, faces: np.ndarray, report: DemoReport) -> None:
    from sfpt_warp.mesh import save_mesh

    save_mesh(path, project_vertices, faces)
    report.files.append(path)


def render_preview(path, source: dict, targets: dict, size: int = 200) -> np.ndarray:
    """The demo's PNG: a row per pose ("rest" first), a column per character.

    Args:
        path: PNG to write (None: only return the image).
        source: {"rest": (verts (N, 3), faces), pose: (verts, faces), ...}, project frame.
        targets: name -> {"rest": (verts, faces), pose: (verts, faces), ..., "colors": (N, 3)}.
        size: panel size in pixels.
    Returns:
        (H, W, 3) uint8 image; within a row every character has the same scale (sizes compare).
    """
    from sfpt_warp.render import render_views

    rows = []
    for pose in source:
        view = POSE_VIEWS.get(pose, "front")
        label = "rest" if pose == "rest" else pose
        meshes = [(*source[pose], None, f"source {label}")]
        meshes += [(*t[pose], t.get("colors"), f"{name} {label}") for name, t in targets.items()]
        rows.append(render_views(meshes, None, views=(view,), size=size, same_scale=True))
    image = np.concatenate(rows, axis=0)
    if path is not None:
        from PIL import Image

        with atomic_path(path) as tmp:
            Image.fromarray(image).save(tmp, format="PNG")
    return image


def run_demo(out_dir="sfpt_demo", device="cpu", refine: bool = False, assets_dir=None,
             weights=None, verbose: bool = True) -> DemoReport:
    """Transfer every bundled pose onto every bundled target; write meshes, GLBs, a preview.

    Args:
        out_dir: output folder (created).
        device: "cpu" (default), "cuda", "cuda:N".
        refine: also run test-time refinement of the part transforms (slower).
        assets_dir: the characters (default: the bundled ``ASSETS_DIR``).
        weights: a ``.safetensors`` file (default: the bundled weights).
        verbose: print what is done (files, timings, sanity numbers).
    Returns:
        DemoReport (also written as ``summary.json`` in ``out_dir``).
    Raises:
        InputError: missing assets / weights, an unusable device, an output folder that cannot
            be created.
    """
    from tqdm import tqdm

    from sfpt_warp.evaluate.metrics import edge_length_change, pmd
    from sfpt_warp.mesh import load_mesh, to_project_frame, unique_edges
    from sfpt_warp.motion import transfer_sequence
    from sfpt_warp.render import part_colors
    from sfpt_warp.transfer import PoseTransfer

    t_start = time.perf_counter()
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise InputError(f"cannot create the output folder ({e.strerror})", out) from None
    assets = load_assets(assets_dir)
    pose_names = list(assets.poses)
    pt = PoseTransfer.from_pretrained(weights, device)
    report = DemoReport(out_dir=out, device=str(pt.device), refine=bool(refine))
    report.timings["load"] = time.perf_counter() - t_start
    _say(f"model on {pt.device}, {pt.precision} ({'bundled weights' if weights is None else weights}); "
         f"{len(pose_names)} poses x {len(assets.targets)} targets"
         f"{' (refined)' if refine else ''}  [{report.timings['load']:.1f} s]", verbose)

    src_rest = load_mesh(assets.source_rest)
    preview_src = {"rest": (src_rest.vertices, src_rest.faces)}
    for p, path in assets.poses.items():
        preview_src[p] = (load_mesh(path).vertices, src_rest.faces)
    preview_tgt = {}
    _say("per pose: edges = mean edge-length change vs the target's rest (ground truth's in "
         "brackets); PMD = mean vertex distance to the ground truth, % of the target's height "
         "(leaving the target at rest in brackets); cycle = the cycle check, computed without the "
         "ground truth (above 2: flagged)", verbose)
    report.timings["transfer"] = {}
    t_write = 0.0
    bar = tqdm(assets.targets.items(), desc="targets", unit="target", disable=None, leave=False)
    for name, tgt_path in bar:
        t0 = time.perf_counter()
        seq = transfer_sequence(pt, assets.source_rest, [str(assets.poses[p]) for p in pose_names],
                                str(tgt_path), refine=refine, fps=GLB_FPS, check=True)
        report.timings["transfer"][name] = time.perf_counter() - t0
        t1 = time.perf_counter()
        rest = to_project_frame(seq.rest_vertices, seq.up, seq.front)
        edges = unique_edges(seq.faces, len(rest))
        preview_tgt[name] = {"rest": (rest, seq.faces)}
        preview_tgt[name]["colors"] = part_colors(seq.weights)
        for i, pose in enumerate(pose_names):
            posed = to_project_frame(seq.vertices[i], seq.up, seq.front)
            path = out / f"{name}_{pose}.obj"
            _save(path, posed, seq.faces, report)
            report.meshes[(name, pose)] = path
            preview_tgt[name][pose] = (posed, seq.faces)
            report.edge_change[(name, pose)] = 100.0 * edge_length_change(posed, rest, edges)
            report.cycle[(name, pose)] = float(seq.cycle_errors[i])
            gt = assets.ground_truth.get((name, pose))
            if gt is not None and gt.shape == posed.shape:
                report.pmd[(name, pose)] = pmd(posed, gt, rest)
                report.pmd_rest[(name, pose)] = pmd(rest, gt, rest)
                report.edge_change_gt[(name, pose)] = 100.0 * edge_length_change(gt, rest, edges)
        glb = out / f"{name}_animated.glb"
        seq.save(glb)
        report.files.append(glb)
        report.glbs[name] = glb
        t_write += time.perf_counter() - t1
        _say(_target_line(name, seq, pose_names, report), verbose)
    bar.close()
    report.timings["write"] = t_write

    t0 = time.perf_counter()
    report.preview = out / "preview.png"
    render_preview(report.preview, preview_src, preview_tgt)
    report.files.append(report.preview)
    report.timings["preview"] = time.perf_counter() - t0
    report.timings["total"] = time.perf_counter() - t_start
    summary = out / "summary.json"
    report.files.append(summary)
    write_atomic(summary, json.dumps(report.as_dict(), indent=1) + "\n")
    for p in report.files:
        _say(f"wrote {p}", verbose)
    tt = report.timings
    _say(f"done in {tt['total']:.1f} s (model {tt['load']:.1f} s, transfer "
         f"{sum(tt['transfer'].values()):.1f} s, write {tt['write']:.1f} s, preview "
         f"{tt['preview']:.1f} s)", verbose)
    return report


def _target_line(name: str, seq, pose_names, report: DemoReport) -> str:
    """One printed line per target: vertices, time, edge change and PMD per pose."""
    parts = []
    for p in pose_names:
        s = f"{p}: edges {report.edge_change[(name, p)]:.1f} %"
        if (name, p) in report.pmd:
            s = (f"{s} (truth {report.edge_change_gt[(name, p)]:.1f} %), PMD "
                 f"{report.pmd[(name, p)]:.2f} (at rest {report.pmd_rest[(name, p)]:.2f})")
        parts.append(f"{s}, cycle {report.cycle[(name, p)]:.2f}")
    return (f"{name}: {seq.vertices.shape[1]} vertices, {len(seq)} poses in "
            f"{report.timings['transfer'][name]:.1f} s; " + "; ".join(parts))
