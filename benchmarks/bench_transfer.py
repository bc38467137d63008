"""Time one pose transfer onto a ~5k-vertex target, warm, with the stage breakdown.

    python benchmarks/bench_transfer.py [--device cpu|cuda] [--reps 5] [--refine] [--mirror]

The target is a bundled demo body subdivided once (4,904 vertices, 9,816 faces), so the network
sees it decimated to <= 5,000 faces; the source is the bundled source body (1,229 vertices).
First-use costs (Warp kernel compilation, model load) are reported separately. The headline is a
*new* target each time (``PoseTransfer``'s caches cleared); a second row a new target with the
same source rest as before (whose preparation and rest half are cached); a third the same source
rest and target again with another pose, which ``PoseTransfer`` serves from its content-keyed
caches (both preparations and rest halves). ``--mirror``: with the test-time mirror average
(``PoseTransfer(..., mirror=True)``, a second network run on the mirrored pair). Prints a table.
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
    t0 = time.perf_counter()
    kw = {"mirror": True} if a.mirror else {}  # (an older PoseTransfer, benchmarked side by side, has no mirror)
    pt = PoseTransfer.from_pretrained(weights=a.weights, device=a.device, **kw)
    t_load = time.perf_counter() - t0
    t0 = time.perf_counter()
    pt.transfer(src_rest, src_pose, tgt, refine=a.refine)
    _sync(a.device)
    t_first = time.perf_counter() - t0
    # warm: the target's preparation (weld, decimate, closest-point map back) is part of a transfer
    warm, stages = [], {"prepare target": [], "network + LBS + map back": []}
    for _ in range(a.reps):
        pt.clear_cache()  # a new target every time: nothing reused but the model and kernels
        t0 = time.perf_counter()
        pt.transfer(src_rest, src_pose, tgt, refine=a.refine)
        _sync(a.device)
        warm.append(time.perf_counter() - t0)
        pt.clear_cache()
        t1 = time.perf_counter()
        pt.prepare(tgt)
        stages["prepare target"].append(time.perf_counter() - t1)
    # a new target each time (its vertices scaled by 1 + 1e-9·i: new content), the same source rest:
    # the source's preparation and rest half come from the caches
    pt.clear_cache()
    pt.transfer(src_rest, src_pose, tgt, refine=a.refine)
    same_src = []
    for i in range(a.reps):
        new_tgt = trimesh.Trimesh(tgt.vertices * (1.0 + 1e-9 * (i + 1)), tgt.faces, process=False)
        t0 = time.perf_counter()
        pt.transfer(src_rest, src_pose, new_tgt, refine=a.refine)
        _sync(a.device)
        same_src.append(time.perf_counter() - t0)
    # the same source rest and target again, other pose: served from PoseTransfer's caches
    pt.transfer(src_rest, src_pose, tgt, refine=a.refine)
    again = []
    for i in range(a.reps):
        t0 = time.perf_counter()
        pt.transfer(src_rest, src_other if i % 2 else src_pose, tgt, refine=a.refine)
        _sync(a.device)
        again.append(time.perf_counter() - t0)
    med = statistics.median(warm)
    stages["network + LBS + map back"] = [w - p for w, p in zip(warm, stages["prepare target"])]
    dev = torch.cuda.get_device_name() if a.device.startswith("cuda") else f"{platform.machine()} CPU ({torch.get_num_threads()} threads)"
    how = ("mirror average" if getattr(pt, "mirror", False) else "network alone") + (", refinement" if a.refine else "")
    print(f"## One transfer, {len(tgt.vertices)}-vertex target, on {dev} ({how})\n")
    print("| what | ms |\n|---|---:|")
    print(f"| model load (first use) | {1e3 * t_load:.0f} |")
    print(f"| first transfer (kernel load included) | {1e3 * t_first:.0f} |")
    print(f"| **warm transfer, new target, median of {a.reps}** | **{1e3 * med:.0f}** |")
    for k, v in stages.items():
        print(f"| ... of which {k} | {1e3 * statistics.median(v):.0f} |")
    print(f"| warm transfer, new target, same source rest as before (its preparation and rest half cached), "
          f"median of {a.reps} | {1e3 * statistics.median(same_src):.0f} |")
    print(f"| warm transfer, same source rest and target again (cached preparation and rest halves; "
          f"another pose), median of {a.reps} | {1e3 * statistics.median(again):.0f} |")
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
