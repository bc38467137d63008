"""Benchmark the Warp ops against the plain-torch references (eager and torch.compile).

Forward+backward of each op and of the fused step "centroids -> Procrustes -> LBS -> edge loss",
K = 40, side by side in one run, medians of repeated timings. Prints tables and writes them to
``docs/benchmarks/kernels_<device>.md`` (collected into docs/benchmarks.md by hand).

    python benchmarks/bench_kernels.py --device cpu            # this CPU: overhead, inference, a reduced grid
    python benchmarks/bench_kernels.py --device cuda           # the GPU: the full grid + LBS bandwidth
    python benchmarks/bench_kernels.py --overhead              # only per-call overhead (B=1, N=100, 200 calls)
    python benchmarks/bench_kernels.py --inference             # only forward-only B=1 (dense and top-k LBS)

On CPU torch gets 1 intra-op thread by default (``--torch-threads``), like Warp's CPU backend:
with 2 threads on a loaded 2-core machine torch's parallel kernels stall (a 74 µs LBS took 15 ms).

Rows that would not fit in memory or time are skipped and marked.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import torch
import warp as wp

from sfpt_warp import ops, reference

K = 40


def _sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def timeit(fn, device: str, reps: int, warmup: int = 2, budget_s: float = 10.0) -> float:
    """Median wall time of ``fn()`` in milliseconds (synchronised on CUDA)."""
    for _ in range(warmup):
        fn()
    _sync(device)
    times = []
    t_start = time.perf_counter()
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        _sync(device)
        times.append((time.perf_counter() - t0) * 1e3)
        if time.perf_counter() - t_start > budget_s and len(times) >= 3:
            break
    return statistics.median(times)


def make_case(B: int, N: int, device: str, seed: int = 0):
    """Random rest/posed meshes with smooth soft weights and a ring-like edge list (6 edges a vertex)."""
    g = torch.Generator(device="cpu").manual_seed(seed)
    X = torch.rand(B, N, 3, generator=g)
    # soft weights concentrated around K random seeds (like a trained network's)
    seeds = torch.rand(K, 3, generator=g)
    d = torch.cdist(X, seeds.expand(B, K, 3))
    W = torch.softmax(-d / 0.05, dim=-1)
    ang = torch.rand(B, K, 3, generator=g) * 0.5
    Y = X + 0.01 * torch.randn(B, N, 3, generator=g)
    idx = torch.arange(N)
    edges = torch.stack([torch.stack([idx, (idx + o) % N], 1) for o in (1, 7, 31)], 0).reshape(-1, 2)
    edges = edges.to(torch.int32).expand(B, -1, -1).contiguous()
    return [t.to(device) for t in (X, Y, W, edges)] + [ang.to(device)]


def rot_from_axis_angle(a: torch.Tensor) -> torch.Tensor:
    theta = a.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    k = a / theta
    Kx = torch.zeros(*a.shape[:-1], 3, 3, dtype=a.dtype, device=a.device)
    Kx[..., 0, 1], Kx[..., 0, 2] = -k[..., 2], k[..., 1]
    Kx[..., 1, 0], Kx[..., 1, 2] = k[..., 2], -k[..., 0]
    Kx[..., 2, 0], Kx[..., 2, 1] = -k[..., 1], k[..., 0]
    s, c = torch.sin(theta)[..., None], torch.cos(theta)[..., None]
    eye = torch.eye(3, dtype=a.dtype, device=a.device).expand_as(Kx)
    return eye + s * Kx + (1 - c) * (Kx @ Kx)


def fused_step(lib, X, Y, W, edges):
    """Centroids -> Procrustes -> LBS -> edge loss (+ L1 to Y); returns a scalar loss."""
    C = lib.part_centroids(X, W)
    R, t = lib.weighted_procrustes(X, Y, W)
    V = lib.lbs(X, W, C, R, t)
    return lib.edge_length_loss(V, X, edges, squared=True, reduction="mean") + (V - Y).abs().mean()


def op_fns(lib, X, Y, W, edges, R, t):
    C = lib.part_centroids(X.detach(), W.detach())
    return {
        "centroids": lambda: lib.part_centroids(X, W).sum(),
        "procrustes": lambda: sum(z.sum() for z in lib.weighted_procrustes(X, Y, W)),
        "lbs": lambda: lib.lbs(X, W, C, R, t).sum(),
        "edge_loss": lambda: lib.edge_length_loss(Y, X, edges, reduction="sum"),
        "fused": lambda: fused_step(lib, X, Y, W, edges),
    }


def affine_rows(rotations, centres, translations):
    """Per-part affine transforms [R | C + t − R C] as rows of 12: (B, K, 12)."""
    offset = centres + translations - (rotations @ centres[..., None]).squeeze(-1)
    return torch.cat([rotations, offset[..., None]], -1).reshape(*centres.shape[:2], 12)


def apply_blended(rest, M):
    """v' = M[:, :3] v + M[:, 3] for per-vertex blended transforms M (B, N, 12)."""
    M = M.view(*rest.shape[:2], 3, 4)
    return (M[..., :3] * rest[:, :, None, :]).sum(-1) + M[..., 3]


def torch_lbs_blend_first(rest, weights, centres, rotations, translations):
    """Best dense torch LBS found: blend the transforms first, (N, K) @ (K, 12), then apply."""
    return apply_blended(rest, torch.matmul(weights, affine_rows(rotations, centres, translations)))


def torch_lbs_sparse_csr(rest, weights_csr, centres, rotations, translations):
    """Best sparse torch LBS found (B = 1): CSR (N, K) top-k weights @ (K, 12), then apply."""
    A = affine_rows(rotations, centres, translations)[0]
    return apply_blended(rest, (weights_csr @ A)[None])


def torch_lbs_sparse_bag(rest, idx, w, centres, rotations, translations):
    """Sparse torch LBS with ``embedding_bag`` (weighted sum of k gathered transform rows)."""
    B, N, k = idx.shape
    A = affine_rows(rotations, centres, translations)
    flat = (idx.long() + torch.arange(B, device=idx.device)[:, None, None] * A.shape[1]).reshape(-1, k)
    M = torch.nn.functional.embedding_bag(flat, A.reshape(-1, 12), per_sample_weights=w.reshape(-1, k), mode="sum")
    return apply_blended(rest, M.view(B, N, 12))


def torch_centroids_matmul(verts, weights):
    """Best dense torch centroids found (all rows valid): (K, N) @ (N, 3), regularised like the op."""
    num = torch.matmul(weights.transpose(-1, -2), verts) + 1e-6 * verts.mean(1, keepdim=True)
    return num / (weights.sum(-2) + 1e-6)[..., None]


def inference_rows(device: str, reps: int, N: int = 5000, k: int = 8) -> list[str]:
    """Forward only (no grad), B = 1: LBS and centroids + LBS, dense and top-k, Warp vs torch."""
    X, _, W, _, ang = make_case(1, N, device)
    R = rot_from_axis_angle(ang)
    t = 0.01 * torch.ones(1, K, 3, device=device)
    idx, wk = ops.topk_weights(W, k)
    W_csr = torch.zeros_like(W[0]).scatter_(-1, idx[0].long(), wk[0]).to_sparse_csr()
    C = ops.part_centroids(X, W)
    cases = {
        "lbs, dense": {
            "warp": lambda: ops.lbs(X, W, C, R, t),
            "torch reference (einsum)": lambda: reference.lbs(X, W, C, R, t),
            "torch blend-first (matmul)": lambda: torch_lbs_blend_first(X, W, C, R, t),
        },
        f"lbs, top-{k}": {
            "warp": lambda: ops.lbs_sparse(X, idx, wk, C, R, t),
            "torch CSR matmul": lambda: torch_lbs_sparse_csr(X, W_csr, C, R, t),
            "torch embedding_bag": lambda: torch_lbs_sparse_bag(X, idx, wk, C, R, t),
        },
        "centroids": {
            "warp": lambda: ops.part_centroids(X, W),
            "torch reference (einsum)": lambda: reference.part_centroids(X, W),
            "torch matmul": lambda: torch_centroids_matmul(X, W),
        },
        "centroids + lbs, dense": {
            "warp": lambda: ops.lbs(X, W, ops.part_centroids(X, W), R, t),
            "torch best (matmul + blend-first)": lambda: torch_lbs_blend_first(X, W, torch_centroids_matmul(X, W), R, t),
        },
        f"centroids + lbs, top-{k}": {
            "warp": lambda: ops.lbs_sparse(X, idx, wk, ops.part_centroids(X, W), R, t),
            "torch best (matmul + CSR)": lambda: torch_lbs_sparse_csr(X, W_csr, torch_centroids_matmul(X, W), R, t),
        },
    }
    with torch.no_grad():
        err = (ops.lbs_sparse(X, idx, wk, C, R, t) - ops.lbs(X, W, C, R, t)).norm(dim=-1)
        for fns in cases.values():  # every formulation computes the same thing
            outs = [f() for f in fns.values()]
            for o in outs[1:]:
                torch.testing.assert_close(o, outs[0], atol=1e-4, rtol=1e-4)
        rows = [f"B = 1, N = {N}, K = {K}, top-k k = {k} (renormalised), float32, no grad, median ms; "
                f"ratio = best torch / Warp (> 1: Warp faster). Top-{k} vs dense LBS on these weights: "
                f"max vertex error {err.max():.4f}, mean {err.mean():.4f} (unit-cube mesh).", "",
                "| case | warp ms | torch variants (ms) | best torch / warp |", "|---|---:|---|---:|"]
        for name, fns in cases.items():
            times = {lname: timeit(f, device, reps, warmup=3) for lname, f in fns.items()}
            w = times.pop("warp")
            best = min(times.values())
            variants = ", ".join(f"{n} {v:.3f}" for n, v in times.items())
            rows.append(f"| {name} | {w:.3f} | {variants} | {best / w:.2f} |")
            print(rows[-1], flush=True)
    return rows


class RefLib:
    """The torch reference functions, optionally torch.compile'd (compiled once per op)."""

    def __init__(self, compiled: bool):
        names = ["part_centroids", "weighted_procrustes", "lbs", "edge_length_loss"]
        for n in names:
            f = getattr(reference, n)
            setattr(self, n, torch.compile(f, dynamic=False) if compiled else f)


def copy_bandwidth_gbs(device: str) -> float:
    """Device-to-device copy bandwidth (bytes read + written) in GB/s, median of 20."""
    x = torch.empty(256 * 1024 * 1024 // 4, dtype=torch.float32, device=device)  # 256 MiB
    y = torch.empty_like(x)
    ms = timeit(lambda: y.copy_(x), device, reps=20)
    return 2 * x.numel() * 4 / (ms * 1e-3) / 1e9


def lbs_forward_bandwidth(device: str, B: int, N: int) -> tuple[float, float, float]:
    """LBS forward (no grad) at (B, N): ms, fewest bytes moved, achieved GB/s."""
    X, Y, W, edges, ang = make_case(B, N, device)
    R = rot_from_axis_angle(ang)
    t = 0.01 * torch.ones(B, K, 3, device=device)
    C = ops.part_centroids(X, W)
    with torch.no_grad():
        ms = timeit(lambda: ops.lbs(X, W, C, R, t), device, reps=20)
    nbytes = 4 * (X.numel() + W.numel() + X.numel() + C.numel() + R.numel() + t.numel())
    return ms, nbytes, nbytes / (ms * 1e-3) / 1e9


class LaunchCounter:
    """Counts ``wp.launch`` calls while active (the kernel files call ``wp.launch`` by attribute)."""

    def __init__(self):
        import warp as wp

        self._wp, self.count = wp, 0

    def __enter__(self):
        self._orig = self._wp.launch

        def counting(*a, **kw):
            self.count += 1
            return self._orig(*a, **kw)

        self._wp.launch = counting
        return self

    def __exit__(self, *exc):
        self._wp.launch = self._orig


def overhead_rows(device: str, reps: int, B: int = 1, N: int = 100) -> list[str]:
    """Per-call wall time at a tiny size (B=1, N=100, K=40): median of ``reps`` calls, forward
    (no grad) and forward+backward, Warp op vs torch reference, with Warp launches per call."""
    X, Y, W, edges, ang = make_case(B, N, device)
    R = rot_from_axis_angle(ang)
    t = 0.01 * torch.ones(B, K, 3, device=device)
    leaves = (X, Y, W, R, t)
    rows = ["| op | warp fwd µs | warp fwd+bwd µs | launches fwd / fwd+bwd | torch fwd µs | torch fwd+bwd µs |",
            "|---|---:|---:|---:|---:|---:|"]
    for leaf in leaves:
        leaf.requires_grad_(True)
    fns = {lname: op_fns(lib, X, Y, W, edges, R, t) for lname, lib in (("warp", ops), ("torch", RefLib(False)))}
    for oname in fns["warp"]:
        res = {}
        for lname, d in fns.items():
            fn = d[oname]

            def fwd(fn=fn):
                with torch.no_grad():
                    fn()

            def fwd_bwd(fn=fn):
                for leaf in leaves:
                    leaf.grad = None
                fn().backward()

            res[lname] = [1e3 * timeit(f, device, reps, warmup=5, budget_s=30.0) for f in (fwd, fwd_bwd)]
            if lname == "warp":
                with LaunchCounter() as c1:
                    fwd()
                with LaunchCounter() as c2:
                    fwd_bwd()
                res["launches"] = f"{c1.count} / {c2.count}"
        w, tt = res["warp"], res["torch"]
        rows.append(f"| {oname} | {w[0]:.0f} | {w[1]:.0f} | {res['launches']} | {tt[0]:.0f} | {tt[1]:.0f} |")
        print(rows[-1], flush=True)
    return rows


def _cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return f"{line.split(':', 1)[1].strip()} x{os.cpu_count()}"
    except OSError:
        pass
    return f"{platform.processor() or platform.machine()} CPU x{os.cpu_count()}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--reps", type=int, default=15)
    ap.add_argument("--no-compile", action="store_true", help="skip the torch.compile column")
    ap.add_argument("--out", default=None, help="markdown output (default docs/benchmarks/kernels_<device>.md)")
    ap.add_argument("--overhead", action="store_true", help="only the per-call overhead table (B=1, N=100)")
    ap.add_argument("--inference", action="store_true", help="only the forward-only B=1 table (dense and top-k)")
    ap.add_argument("--torch-threads", type=int, default=None,
                    help="torch intra-op threads (default on CPU: 1, like Warp's CPU backend)")
    ap.add_argument("--grid", default=None, help="B:N pairs, e.g. 1:2500,64:5000 (default depends on device)")
    args = ap.parse_args(argv)
    dev = args.device
    if args.torch_threads or dev == "cpu":
        torch.set_num_threads(args.torch_threads or 1)
    if dev == "cpu":
        grid = [(1, 2500), (1, 5000), (16, 5000)]
    else:
        grid = [(b, n) for b in (1, 16, 64, 256) for n in (2500, 5000, 20000)]
    if args.grid:
        grid = [tuple(int(x) for x in p.split(":")) for p in args.grid.split(",")]
    if dev.startswith("cuda"):
        card = torch.cuda.get_device_name()
        torch.backends.cuda.matmul.allow_tf32 = False
    else:
        card = _cpu_name()
    machine = "2-core shared CPU, noisy" if dev == "cpu" else card
    head = [f"# Kernels on {card} ({dev}; {machine})", "",
            f"torch {torch.__version__} ({torch.get_num_threads()} intra-op thread(s)), warp {wp.__version__}, K = {K}.", ""]
    sections = []
    if args.overhead or (dev == "cpu" and not args.inference):
        print("## per-call overhead", flush=True)
        sections += ["## Per-call overhead (B = 1, N = 100)", "",
                     "Median µs of 200 calls; forward under no_grad, forward+backward w.r.t. every float input.", "",
                     *overhead_rows(dev, reps=200), ""]
    if args.inference or (dev == "cpu" and not args.overhead):
        print("## inference", flush=True)
        sections += ["## Inference: forward only, B = 1", "", *inference_rows(dev, max(args.reps, 30)), ""]
    if args.overhead or args.inference:
        return _write(args, dev, head + sections)
    libs = {"warp": ops, "torch": RefLib(False)}
    if not args.no_compile:
        libs["torch.compile"] = RefLib(True)

    lines = [f"## Forward + backward ({card}, {dev})", "",
             f"K = {K}, float32, forward+backward (gradients w.r.t. every float input), "
             f"median ms; `x` columns = time / Warp time (> 1: Warp faster).", "",
             "| op | B | N | warp ms | torch ms | compile ms | torch/warp | compile/warp |",
             "|---|---:|---:|---:|---:|---:|---:|---:|"]
    print("\n".join(lines), flush=True)
    for B, N in grid:
        try:
            X, Y, W, edges, ang = make_case(B, N, dev)
        except RuntimeError as e:  # out of memory
            print(f"| (B={B}, N={N} skipped: {e.__class__.__name__}) |")
            continue
        R = rot_from_axis_angle(ang)
        t = 0.01 * torch.ones(B, K, 3, device=dev)
        for leaf in (X, Y, W, R, t):
            leaf.requires_grad_(True)
        res: dict[str, dict[str, float]] = {}
        for lname, lib in libs.items():
            for oname, fn in op_fns(lib, X, Y, W, edges, R, t).items():
                def step(fn=fn, leaves=(X, Y, W, R, t)):
                    for leaf in leaves:
                        leaf.grad = None
                    fn().backward()
                try:
                    res.setdefault(oname, {})[lname] = timeit(step, dev, args.reps)
                except (RuntimeError, torch.OutOfMemoryError) as e:
                    res.setdefault(oname, {})[lname] = float("nan")
                    print(f"  {lname}/{oname} B={B} N={N} failed: {str(e).splitlines()[0][:120]}", file=sys.stderr)
                    if dev.startswith("cuda"):
                        torch.cuda.empty_cache()
        for oname, r in res.items():
            w = r.get("warp", float("nan"))
            tt = r.get("torch", float("nan"))
            cc = r.get("torch.compile", float("nan"))
            cms, cx = ("skipped", "—") if cc != cc else (f"{cc:.3f}", f"{cc / w:.2f}")  # nan: not run
            row = f"| {oname} | {B} | {N} | {w:.3f} | {tt:.3f} | {cms} | {tt / w:.2f} | {cx} |"
            lines.append(row)
            print(row, flush=True)
        del X, Y, W, edges, R, t
        if dev.startswith("cuda"):
            torch.cuda.empty_cache()

    if dev.startswith("cuda"):
        bw = copy_bandwidth_gbs(dev)
        extra = ["", f"Copy bandwidth (device-to-device, read + write): **{bw:.0f} GB/s**."]
        for label, flag in (("per-thread blend (SFPT_LBS_TILED=0)", "0"), ("tiled blend (the CUDA default)", "1")):
            previous = os.environ.get("SFPT_LBS_TILED")
            os.environ["SFPT_LBS_TILED"] = flag
            try:
                ms, nbytes, gbs = lbs_forward_bandwidth(dev, 256, 20000)
            finally:
                os.environ.pop("SFPT_LBS_TILED") if previous is None else os.environ.__setitem__("SFPT_LBS_TILED", previous)
            extra.append(f"LBS forward, {label}, B = 256, N = 20000, per-mesh weights (B, N, K): {ms:.3f} ms, "
                         f"fewest bytes {nbytes / 1e9:.3f} GB (rest + weights read, output written, transforms), "
                         f"**{gbs:.0f} GB/s = {100 * gbs / bw:.0f} % of copy bandwidth**.")
        lines += extra
        print("\n".join(extra))
    return _write(args, dev, head + sections + lines)


def _write(args, dev: str, lines: list[str]) -> int:
    out = Path(args.out or f"docs/benchmarks/kernels_{'cuda' if dev.startswith('cuda') else 'cpu'}.md")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(lines) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
