"""``sfpt transfer``: the command line's flags to a posed mesh or an animation on disk, with one
line printed per file written and warnings on stderr (``sfpt_warp.cli`` parses the flags)."""

from __future__ import annotations

import sys
import time
import warnings
from pathlib import Path
from typing import Sequence

import numpy as np

from sfpt_warp.errors import InputError
from sfpt_warp.inputs import TransferWarning, check_fps, clip_frames
from sfpt_warp.mesh import axis_rotation
from sfpt_warp.transfer import MESH_OUTPUTS, PoseTransfer

__all__ = ["transfer_cli"]


def _frame_files(folder: Path) -> list[Path]:
    from sfpt_warp.mesh.io import MESH_EXTENSIONS

    files = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in MESH_EXTENSIONS)
    if not files:
        raise InputError(f"the folder holds no mesh files ({', '.join(MESH_EXTENSIONS)})", folder)
    return files


def _has_animation(path: Path) -> bool:
    """Whether a glTF / GLB file holds at least one animation (JSON only)."""
    from sfpt_warp.mesh.io import read_gltf

    return bool(read_gltf(path).json.get("animations"))


def _source_inputs(items: Sequence[str], clip=None, fps: float | None = None, source_rest=None):
    """--source-rest and --source-posed values -> (source rest, list of frame inputs, fps or None,
    description); ``clip`` and ``fps`` (--clip, --fps) pick and sample the clip of an animated
    glTF source. A BVH clip brings its own source (anny's reference body, ``sfpt_warp.bvh_source``);
    an animated glTF without ``source_rest`` its own bind pose (the file as ``load_mesh`` reads it)."""
    paths = [Path(p) for p in items]
    bvh = [p for p in paths if p.suffix.lower() == ".bvh"]
    if bvh:
        if len(paths) > 1:
            raise InputError("a BVH clip must be the only --source-posed value", bvh[0])
        if source_rest is not None:
            raise InputError("a BVH clip brings its own source body (anny's reference body, posed with "
                             "the clip): drop --source-rest", bvh[0])
        if clip is not None:
            raise InputError("--clip picks a clip of an animated glTF source; a BVH file holds one: drop --clip",
                             bvh[0])
        from sfpt_warp.bvh_source import bvh_source

        src = bvh_source(bvh[0], fps)
        return src.rest_mesh, list(src.frames), src.fps, src.describe()  # its own axes, whatever --up
    if len(paths) == 1 and paths[0].suffix.lower() in (".glb", ".gltf") and paths[0].is_file() \
            and _has_animation(paths[0]):
        frames, fps, name = clip_frames(paths[0], fps, clip)  # (N, 3) arrays in the file's axes
        what = f"clip {name!r} of {paths[0]} ({len(frames)} frames at {fps:g} fps)"
        if source_rest is None:  # the file's own bind pose (load_mesh of it) is the clip's rest
            return str(paths[0]), frames, fps, what + ", its bind pose as the rest"
        return source_rest, frames, fps, what
    if source_rest is None and len(paths) == 1 and paths[0].suffix.lower() in (".glb", ".gltf") \
            and paths[0].is_file():
        raise InputError("holds no animation, so as --source-posed it is one posed mesh and --source-rest "
                         "is needed (the source at rest, with the same vertices); or give an animated glTF "
                         "or a BVH clip, which bring their own rest", paths[0])
    if source_rest is None:
        raise InputError("--source-rest is needed: the source character at rest, with the vertices of "
                         "--source-posed (only a BVH clip or an animated glTF as --source-posed brings "
                         "its own rest)")
    if len(paths) == 1 and paths[0].is_dir():
        files = _frame_files(paths[0])
        what = f"{len(files)} frames from {paths[0]}"
    else:
        for p in paths:
            if p.is_dir():
                raise InputError("a folder of frames must be the only --source-posed value", p)
        files = paths
        what = f"{len(paths)} frame{'s' if len(paths) > 1 else ''}"
    if clip is not None:
        raise InputError("--clip picks a clip of an animated glTF source, but --source-posed is "
                         f"{'an unanimated glTF' if paths[0].suffix.lower() in ('.glb', '.gltf') else 'mesh frames'}"
                         ": drop --clip", paths[0])
    return source_rest, [str(f) for f in files], fps, what


def _glb_note(path: Path, vertices: np.ndarray, up: str, front: str, influences: int) -> str:
    """For a written .glb (read back from the file): what of the target's look it kept, and how
    close its skin lands to the transferred meshes (T, N, 3) or (N, 3) (file axes); "" otherwise."""
    if path.suffix.lower() != ".glb":
        return ""
    from sfpt_warp.export import load_rigged_glb, skin_glb
    from sfpt_warp.mesh import to_project_frame
    from sfpt_warp.mesh.io import read_gltf

    notes = []
    doc = read_gltf(path)  # read once: the look from its JSON, the skin from the same document
    js = doc.json
    mats = js.get("materials", [])
    if js.get("images") or [m.get("name") for m in mats] not in ([], ["matte"]):
        n_img, n_prim = len(js.get("images", [])), len(js["meshes"][0]["primitives"])
        notes.append(f"the target's look kept: {len(mats)} material{'s' * (len(mats) != 1)}, {n_img} "
                     f"image{'s' * (n_img != 1)}, {n_prim} primitive{'s' * (n_prim != 1)}")
    rig = load_rigged_glb(doc)
    want = to_project_frame(np.asarray(vertices, dtype=np.float64).reshape(-1, 3), up, front).reshape(
        np.shape(vertices))
    want = want if want.ndim == 3 else want[None]
    err = float(np.linalg.norm(skin_glb(rig)[-len(want):] - want, axis=-1).max())
    err *= 100.0 / max(float(np.ptp(rig.vertices[:, 1])), 1e-12)
    hint = " (--influences 8 lands closer on most vertices)" if err > 1.0 and influences == 4 else ""
    notes.append(f"its skin within {err:.2f} % of the height of the transferred "
                 f"mesh{'es' if len(want) > 1 else ''}{hint}")
    return "; ".join(notes)


def _verdict(err: float) -> str:
    from sfpt_warp.cycle import UNRELIABLE_ABOVE

    return "likely unreliable" if err > UNRELIABLE_ABOVE else f"at most {UNRELIABLE_ABOVE:g}: no sign of trouble"


def _say(msg: str) -> None:
    print(f"sfpt: {msg}", flush=True)


def _write_preview(result, path: Path) -> None:
    """The result's (or the sequence's) PNG preview (``render_views`` writes it atomically)."""
    t0 = time.perf_counter()
    result.preview(path)
    _say(f"wrote {path} (preview, {time.perf_counter() - t0:.1f} s)")


def transfer_cli(args) -> int:
    """``sfpt transfer``: one pose -> OUT; several frames / a folder / an animated glTF -> animation.

    Prints one line per output written and the timings; warnings go to stderr as
    ``sfpt: warning: ...``. Bad input raises InputError (the CLI prints it and exits 2).
    """
    out = Path(args.out)
    ext = out.suffix.lower()
    if ext not in MESH_OUTPUTS + (".glb",):
        raise InputError(f"cannot write {ext or '(no extension)'!r}: use .obj, .ply or .glb", out)
    if out.parent and not out.parent.exists():
        raise InputError("the output folder does not exist: create it first", out.parent)
    if args.smooth is not None and not (np.isfinite(args.smooth) and args.smooth >= 0):
        raise InputError(f"--smooth must be a number >= 0 (Gaussian sigma in frames), got {args.smooth}")
    fps = getattr(args, "fps", None)
    check_fps(fps, "--fps")
    influences = getattr(args, "influences", 4)
    skin_fit = getattr(args, "skin_fit", "motion")
    preview = None if getattr(args, "preview", None) is None else Path(args.preview)
    if preview is not None:
        if preview.suffix.lower() != ".png":
            raise InputError(f"--preview writes a PNG: give a .png path, got {preview.suffix or '(no extension)'!r}", preview)
        if preview.parent and not preview.parent.exists():
            raise InputError("the preview's folder does not exist: create it first", preview.parent)
    up, front = args.up, args.front
    axis_rotation(up, front)  # validate early
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("always", TransferWarning)
        warnings.simplefilter("ignore", RuntimeWarning)  # numpy on NaN input: reported as an error
        original = warnings.showwarning

        def show(message, category, filename, lineno, file=None, line=None):
            if issubclass(category, TransferWarning):
                print(f"sfpt: warning: {message}", file=sys.stderr, flush=True)
            else:
                original(message, category, filename, lineno, file, line)

        warnings.showwarning = show
        pt = PoseTransfer.from_pretrained(args.weights, args.device, mirror=getattr(args, "mirror", False),
                                          heading=not getattr(args, "no_heading", False),
                                          travel="off" if getattr(args, "no_travel", False) else
                                          "in-place" if getattr(args, "in_place", False) else "keep",
                                          precision=getattr(args, "precision", "auto"),
                                          skinning=getattr(args, "skinning", "linear"))
        source_rest, frames, fps, what = _source_inputs(args.source_posed, getattr(args, "clip", None), fps,
                                                        args.source_rest)
        t_load = time.perf_counter() - t0
        _say(f"model on {pt.device}, {pt.precision} ({'bundled weights' if args.weights is None else args.weights}), "
             f"source: {what}  [{t_load:.1f} s]")
        if len(frames) == 1:
            if args.smooth:
                _say("--smooth ignored: a single frame")
            if getattr(args, "fps", None) is not None:
                _say("--fps ignored: a single frame")
            res = pt.transfer(source_rest, frames[0], args.target, refine=args.refine,
                              up=up, front=front, check=args.check)
            t1 = time.perf_counter()
            res.save(out, fps=fps or 30.0, influences=influences, refit=skin_fit)
            tim = ", ".join(f"{k[:-2]} {v:.1f} s" for k, v in res.timings.items())
            note = _glb_note(out, res.vertices, res.up, res.front, influences)
            _say(f"wrote {out} ({res.n_verts} vertices, {len(res.faces)} faces, 1 pose; {tim}; "
                 f"write {time.perf_counter() - t1:.1f} s{'; ' + note if note else ''})")
            if res.cycle_error is not None:
                _say(f"cycle check: {res.cycle_error:.2f} % of the source's height ({_verdict(res.cycle_error)})")
            if preview is not None:
                _write_preview(res, preview)
        else:
            from sfpt_warp.motion import transfer_sequence

            seq = transfer_sequence(pt, source_rest, frames, args.target,
                                    smooth=args.smooth, refine=args.refine, fps=fps or 30.0,
                                    up=up, front=front, check=args.check)
            t1 = time.perf_counter()
            written = seq.save(out, influences=influences, refit=skin_fit)
            dt_write = time.perf_counter() - t1
            for p in written:
                note = _glb_note(p, seq.vertices, seq.up, seq.front, influences)
                _say(f"wrote {p}" + (f" ({note})" if note else ""))
            tim = ", ".join(f"{k[:-2]} {v:.1f} s" for k, v in seq.timings.items())
            _say(f"{len(seq)} frames at {seq.fps:g} fps, {seq.vertices.shape[1]} vertices "
                 f"each ({tim}; write {dt_write:.1f} s)")
            if seq.cycle_errors is not None:
                e = seq.cycle_errors
                _say(f"cycle check: median {np.median(e):.2f}, worst {e.max():.2f} % of the source's height "
                     f"(frame {int(e.argmax())}; {_verdict(float(e.max()))})")
            if preview is not None:
                _write_preview(seq, preview)
    _say(f"done in {time.perf_counter() - t0:.1f} s")
    return 0
