"""Time one pose transfer onto a ~5k-vertex target, warm, with the stage breakdown.

    python benchmarks/bench_transfer.py [--device cpu|cuda] [--reps 5] [--refine] [--mirror] [--precision P]

The target is a bundled demo body subdivided once (4,904 vertices, 9,816 faces), so the network
sees it decimated to <= 5,000 faces; the source is the bundled source body (1,229 vertices).
First-use costs (Warp kernel compilation, model load) are reported separately. The headline is a
*new* target each time (``PoseTransfer``'s caches cleared); a second row a new target with the
same source rest as before (whose preparation and rest half are cached); a third the same source
rest and target again with another pose, which ``PoseTransfer`` serves from its content-keyed
caches (both preparations and rest halves). ``--mirror``: with the test-time mirror average
(``PoseTransfer(..., mirror=True)``, a second network run on the mirrored pair). ``--precision
float32,bfloat16``: the network's message precision (``PoseTransfer(precision=)``), several side by
side in one process, alternated rep by rep. Prints a table.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time
import warnings

import torch
import trimesh

from sfpt_warp.demo import ASSETS_DIR
from sfpt_warp.transfer import PoseTransfer


def _sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--refine", action="store_true")
    ap.add_argument("--mirror", action="store_true", help="with the mirror average (PoseTransfer mirror=True)")
    ap.add_argument("--weights", default=None, help="weights file (default: the shipped ones)")
    ap.add_argument("--precision", default=None, metavar="P[,P2]",
                    help="PoseTransfer's precision: auto, float32 or bfloat16 (default: its default, auto); "
                         "two or more, comma-separated, are timed side by side, rep by rep alternated")
    ap.add_argument("--refine-steps", type=int, default=300, help="with --refine: also time this many steps, no early stop")
    ap.add_argument("--profile", type=int, default=0, metavar="ROWS",
                    help="also profile one warm new-target transfer (torch.profiler) and print the top ROWS ops")
    ap.add_argument("--pyprofile", type=int, default=0, metavar="ROWS",
                    help="also profile one warm new-target transfer in Python (cProfile: where the host time goes) "
                         "and print the top ROWS functions by cumulative time, then by own time")
    a = ap.parse_args(argv)
    warnings.filterwarnings("ignore", message=".*decimated to")  # expected: the target is above 5k faces
    src_rest = trimesh.load(ASSETS_DIR / "source_rest.ply", process=False)
    src_pose = trimesh.load(ASSETS_DIR / "source_arms_up.ply", process=False)
    src_other = trimesh.load(ASSETS_DIR / "source_wave.ply", process=False)
    tgt = trimesh.load(ASSETS_DIR / "target_heavy.ply", process=False).subdivide()
    labels = a.precision.split(",") if a.precision else [None]
    pts, t_load, t_first = {}, {}, {}
    for p in labels:
        t0 = time.perf_counter()
        # (an older PoseTransfer, benchmarked side by side, may have neither option)
        kw = ({"mirror": True} if a.mirror else {}) | ({"precision": p} if p else {})
        pts[p] = PoseTransfer.from_pretrained(weights=a.weights, device=a.device, **kw)
        t_load[p] = time.perf_counter() - t0
        t0 = time.perf_counter()
        pts[p].transfer(src_rest, src_pose, tgt, refine=a.refine)
        _sync(a.device)
        t_first[p] = time.perf_counter() - t0
    rows = {p: {} for p in labels}
    for i in range(a.reps):  # the precisions alternate rep by rep (the machine's drift hits both)
        for p in labels:
            for k, v in _one_rep(pts[p], src_rest, src_pose, src_other, tgt, i, a).items():
                rows[p].setdefault(k, []).append(v)
    pt = pts[labels[-1]]
    dev = torch.cuda.get_device_name() if a.device.startswith("cuda") else f"{platform.machine()} CPU ({torch.get_num_threads()} threads)"
    how = ("mirror average" if getattr(pt, "mirror", False) else "network alone") + (", refinement" if a.refine else "")
    if len(labels) == 1:
        how += f", {pt.precision} messages" if hasattr(pt, "precision") else ""
    print(f"## One transfer, {len(tgt.vertices)}-vertex target, on {dev} ({how})\n")
    names = [getattr(pts[p], "precision", "ms") for p in labels]
    print("| what | " + " | ".join(f"{n} ms" if len(labels) > 1 else "ms" for n in names) + " |")
    print("|---|" + "---:|" * len(labels))

    def row(what, values, bold=False):
        cells = [f"**{1e3 * v:.0f}**" if bold else f"{1e3 * v:.0f}" for v in values]
        print(f"| {'**' + what + '**' if bold else what} | " + " | ".join(cells) + " |")

    med = {p: {k: statistics.median(v) for k, v in rows[p].items()} for p in labels}
    for what, t in (("model load (first use)", t_load), ("first transfer (kernel load included)", t_first)):
        print(f"| {what} | {1e3 * t[labels[0]]:.0f} |" + " – |" * (len(labels) - 1))  # first use: the first only
    row(f"warm transfer, new target, median of {a.reps}", [med[p]["new"] for p in labels], bold=True)
    row("... of which prepare target", [med[p]["prepare"] for p in labels])
    row("... of which network + LBS + map back", [statistics.median(
        [w - q for w, q in zip(rows[p]["new"], rows[p]["prepare"])]) for p in labels])
    row(f"warm transfer, new target, same source rest as before (its preparation and rest half cached), "
        f"median of {a.reps}", [med[p]["same_source"] for p in labels])
    row(f"warm transfer, same source rest and target again (cached preparation and rest halves; "
        f"another pose), median of {a.reps}", [med[p]["again"] for p in labels])
    if a.refine:
        graphs = (False, True) if a.device.startswith("cuda") else (False,)  # eager and CUDA graph side by side
        for graph in graphs:
            ms = 1e3 * refine_fixed_steps(pt, src_rest, src_pose, tgt, a.refine_steps, a.reps, a.device, graph)
            how = ", CUDA graph" if graph else (", eager" if len(graphs) > 1 else "")
            print(f"| refinement alone, {a.refine_steps} steps, no early stop{how} (median of {a.reps}) | {ms:.0f} |")
    if a.profile:
        profile_transfer(pt, src_rest, src_pose, tgt, a.device, a.profile)
    if a.pyprofile:
        pyprofile_transfer(pt, src_rest, src_pose, tgt, a.device, a.pyprofile)
    return 0


def _one_rep(pt, src_rest, src_pose, src_other, tgt, i: int, a) -> dict[str, float]:
    """One rep of each timed row (seconds): a new target (nothing reused but the model and the
    kernels; the target's preparation — weld, decimate, closest-point map back — timed apart too);
    a new target (vertices scaled by 1 + 1e-9·(i + 1): new content) with the source rest cached;
    the same source rest and target again with another pose (PoseTransfer's content-keyed caches)."""
    out = {}
    pt.clear_cache()
    t0 = time.perf_counter()
    pt.transfer(src_rest, src_pose, tgt, refine=a.refine)
    _sync(a.device)
    out["new"] = time.perf_counter() - t0
    pt.clear_cache()
    t0 = time.perf_counter()
    pt.prepare(tgt)
    out["prepare"] = time.perf_counter() - t0
    pt.clear_cache()
    pt.transfer(src_rest, src_pose, tgt, refine=a.refine)  # the source rest into the caches
    new_tgt = trimesh.Trimesh(tgt.vertices * (1.0 + 1e-9 * (i + 1)), tgt.faces, process=False)
    t0 = time.perf_counter()
    pt.transfer(src_rest, src_pose, new_tgt, refine=a.refine)
    _sync(a.device)
    out["same_source"] = time.perf_counter() - t0
    pt.transfer(src_rest, src_pose, tgt, refine=a.refine)  # this target into the caches
    t0 = time.perf_counter()
    pt.transfer(src_rest, src_other if i % 2 else src_pose, tgt, refine=a.refine)
    _sync(a.device)
    out["again"] = time.perf_counter() - t0
    return out


def pyprofile_transfer(pt, src_rest, src_pose, tgt, device: str, rows: int) -> None:
    """Print cProfile's top ``rows`` functions (cumulative, then own time) of one warm new-target transfer:
    on a GPU, the host side (Python, launches, synchronisations) that torch.profiler's op table
    does not add up."""
    import cProfile
    import io
    import pstats

    pt.clear_cache()
    prof = cProfile.Profile()
    prof.enable()
    pt.transfer(src_rest, src_pose, tgt)
    _sync(device)
    prof.disable()
    buf = io.StringIO()
    stats = pstats.Stats(prof, stream=buf)
    stats.sort_stats("cumulative").print_stats(rows)
    stats.sort_stats("tottime").print_stats(rows)
    print("\n## Python profile of one warm new-target transfer (by cumulative, then by own time)\n")
    print(buf.getvalue())


def profile_transfer(pt, src_rest, src_pose, tgt, device: str, rows: int) -> None:
    """Print torch.profiler's top ``rows`` ops of one warm new-target transfer (by self time on the
    device: CUDA time on a GPU, CPU time otherwise) and the count of op calls."""
    from torch.profiler import ProfilerActivity, profile

    cuda = device.startswith("cuda")
    acts = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if cuda else [])
    pt.clear_cache()
    with profile(activities=acts) as prof:
        pt.transfer(src_rest, src_pose, tgt)
        _sync(device)
    events = prof.key_averages()
    calls = sum(e.count for e in events if e.key.startswith("aten::"))
    print(f"\n## Profile of one warm new-target transfer ({calls} aten op calls)\n")
    print(events.table(sort_by="self_cuda_time_total" if cuda else "self_cpu_time_total", row_limit=rows))


def refine_fixed_steps(pt, src_rest, src_pose, tgt, steps: int, reps: int, device: str, graph: bool = False) -> float:
    """Median seconds of ``steps`` refinement steps on the network's prediction, early stop off
    (``graph``: the steps as a captured CUDA graph, capture included)."""
    from sfpt_warp.mesh.topology import unique_edges
    from sfpt_warp.refine import refine_transforms

    src, prep, _, pred, _ = pt.run(src_rest, [src_pose], tgt)
    dev, dt = pred.quats.device, pred.quats.dtype
    rest = torch.as_tensor(prep.net.vertices, dtype=dt, device=dev)[None].contiguous()
    edges = torch.as_tensor(unique_edges(prep.net.faces, len(prep.net.vertices)), dtype=torch.int64, device=dev)
    times = []
    for _ in range(reps):
        _sync(device)
        t0 = time.perf_counter()
        _, _, info = refine_transforms(rest, pred.weights, pred.centres.reshape(1, -1, 3).contiguous(), pred.quats, pred.translations,
                                       edges, source=(pred.src_rot.to(dt), pred.src_trans.to(dt)), steps=steps,
                                       tol=0.0, graph=graph)
        _sync(device)
        times.append(time.perf_counter() - t0)
        assert int(info.steps.max()) == steps, info.steps
    return statistics.median(times)


if __name__ == "__main__":
    raise SystemExit(main())
