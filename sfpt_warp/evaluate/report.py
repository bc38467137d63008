"""Write an evaluation's results: Markdown and JSON tables, PNG plots, and a picture of one case.

Files written into ``out_dir`` by :func:`write_report`:
    * ``results.json`` -- summary per dataset x method, per-case rows, per-sequence jitter, units.
    * ``results.md`` -- one table per dataset (what a person reads).
    * ``pmd_<dataset>.png`` -- bar chart of PMD (mean, with median markers) per method.
    * ``hist_<dataset>.png`` -- per-case PMD histogram per method.
    * ``case_<dataset>.png`` -- the case that moves most: source posed, target ground truth and
      every method's prediction (coloured by per-vertex error), front and side projections.
Plots use matplotlib's Agg backend (no display needed).
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np

from sfpt_warp.atomic import write_atomic

from sfpt_warp.evaluate.harness import Example, Results

UNITS = {
    "pmd": "mean per-vertex L2 distance, % of the target's rest height",
    "pmd_centred": "as pmd, after subtracting each mesh's vertex mean",
    "pmd2": "NPT variant: mean squared distance, (% of height)^2 (= mean squared distance on a height-1 mesh x 1e4)",
    "pmd2_centred": "as pmd2, centred",
    "edge": "mean relative edge-length change of the prediction vs the target rest (fraction)",
    "edge_gt": "the same for the ground truth (how much the true pose stretches edges)",
    "sem_pred_to_gt / sem_gt_to_pred": "semantic consistency of predicted parts, in [0, 1] (methods with weights)",
    "jitter_acc_error": "mean || accel(pred) - accel(gt) ||, % of height per frame^2 (sequences)",
    "jitter_acc_pred / jitter_acc_gt": "mean || accel || of prediction / ground truth, % of height per frame^2",
    "seconds": "wall-clock seconds per prediction",
}


def _safe(name: str) -> str:
    """A file-name-safe version of a dataset name."""
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name).strip("_") or "dataset"


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.floating, float)):
        return None if not math.isfinite(float(x)) else float(x)
    if isinstance(x, np.integer):
        return int(x)
    return x


def results_dict(res: Results) -> dict:
    """The JSON document (NaN -> null)."""
    return _jsonable({"units": UNITS, "datasets": res.datasets, "methods": res.methods,
                      "summary": res.summary, "sequences": res.sequences, "rows": res.rows})


def _fmt(x, digits: int = 3) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "–"
    return f"{x:.{digits}f}"


def markdown_tables(res: Results) -> str:
    """One Markdown table per dataset: PMDs, NPT, edge change, semantic scores, jitter, speed."""
    out = []
    head = ("| method | n | PMD mean | PMD median | PMD centred | NPT (%²) | NPT centred | edge Δ % (GT) "
            "| sem P→G | sem G→P | jitter acc err | s/case |")
    sep = "|" + "|".join(["---"] * (head.count("|") - 1)) + "|"
    for d in res.datasets:
        rows = res.table(d)
        skipped = rows[0]["skipped"] if rows else 0
        out.append(f"### {d}\n")
        if skipped:
            out.append(f"{skipped} unpaired case(s) skipped.\n")
        out += [head, sep]
        for s in rows:
            edge = f"{_fmt(100 * s['edge_mean'], 2)} ({_fmt(100 * s['edge_gt_mean'], 2)})"
            sem_n = f" ({s['sem_characters']} ch.)" if s["sem_characters"] else ""
            out.append(
                f"| {s['method']} | {s['count']} | {_fmt(s['pmd_mean'])} | {_fmt(s['pmd_median'])} "
                f"| {_fmt(s['pmd_centred_mean'])} | {_fmt(s['pmd2_mean'])} | {_fmt(s['pmd2_centred_mean'])} "
                f"| {edge} | {_fmt(s['sem_pred_to_gt'])}{sem_n} | {_fmt(s['sem_gt_to_pred'])} "
                f"| {_fmt(s['jitter_acc_error'], 4)} | {_fmt(s['seconds_mean'], 4)} |")
        out.append("")
    return "\n".join(out)


def markdown_report(res: Results, images: dict[str, list[str]]) -> str:
    """The whole ``results.md``: units, tables, links to the PNGs."""
    lines = ["# Evaluation results", "",
             "PMD = mean per-vertex L2 distance in % of the target's rest height (network space, "
             "height 1); NPT = mean squared distance in (% of height)²; centred = both meshes' "
             "vertex means subtracted; edge Δ = mean relative edge-length change vs the target rest, "
             "in % (ground truth's own change in brackets); sem = semantic consistency (methods with "
             "weights, distinct target characters); jitter = mean acceleration error over sequences, "
             "% of height per frame².", "", markdown_tables(res)]
    for d in res.datasets:
        for img in images.get(d, []):
            lines.append(f"![{d}]({img})")
        lines.append("")
    return "\n".join(lines)


# --------------------------------------------------------------------------- plots
def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_pmd_bars(res: Results, dataset: str, path: Path) -> None:
    """Bar chart: PMD mean (bars, ±std) and centred PMD per method; median as black ticks."""
    plt = _plt()
    rows = res.table(dataset)
    x = np.arange(len(rows))
    fig, ax = plt.subplots(figsize=(1.6 + 1.3 * len(rows), 3.6), dpi=110)
    ax.bar(x - 0.2, [r["pmd_mean"] for r in rows], 0.4, yerr=[r["pmd_std"] for r in rows], capsize=3,
           label="PMD (mean ± std)", color="#4c72b0")
    ax.bar(x + 0.2, [r["pmd_centred_mean"] for r in rows], 0.4, label="PMD centred", color="#dd8452")
    ax.scatter(x - 0.2, [r["pmd_median"] for r in rows], marker="_", s=300, color="k", zorder=3, label="median")
    ax.set_xticks(x, [r["method"] for r in rows])
    ax.set_ylabel("PMD (% of height)")
    ax.set_title(f"{dataset}: {rows[0]['count'] if rows else 0} cases")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_pmd_hist(res: Results, dataset: str, path: Path) -> None:
    """Per-case PMD histograms, one step curve per method, shared bins."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5.5, 3.6), dpi=110)
    vals = {m: np.array([r["pmd"] for r in res.rows if r["dataset"] == dataset and r["method"] == m]) for m in res.methods}
    allv = np.concatenate([v for v in vals.values() if v.size] or [np.zeros(1)])
    bins = np.linspace(0.0, max(float(allv.max()), 1e-6) * 1.02, 25)
    for m, v in vals.items():
        if v.size:
            ax.hist(v, bins=bins, histtype="step", linewidth=1.6, label=m)
    ax.set_xlabel("per-case PMD (% of height)")
    ax.set_ylabel("cases")
    ax.set_title(dataset)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


# view name -> (screen-x axis, screen-x sign, depth axis, depth sign); +Y up, +Z front.
_VIEWS = {"front": (0, 1.0, 2, 1.0), "side": (2, -1.0, 0, 1.0)}


def _draw_mesh(ax, verts: np.ndarray, faces: np.ndarray, view: str, colors=None, max_faces: int = 30000) -> None:
    """Painter's-algorithm projection of a mesh with Lambert shading (light from the viewer).

    Front view: camera at +Z looking at -Z (screen right = +X, the character's left). Side view:
    camera at +X (screen right = -Z). ``colors``: (N,) values in [0, 1] mapped through a colormap
    per face (mean of its vertices), or None for grey.
    """
    import matplotlib
    from matplotlib.collections import PolyCollection

    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if len(f) > max_faces:
        f = f[np.linspace(0, len(f) - 1, max_faces).astype(np.int64)]
    sx, ssign, dz, dsign = _VIEWS[view]
    tri = verts[f]  # (F, 3, 3)
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-20
    shade = 0.35 + 0.65 * np.abs(n[:, dz])
    depth = dsign * tri[:, :, dz].mean(axis=1)
    order = np.argsort(depth)
    xy = np.stack([ssign * tri[:, :, sx], tri[:, :, 1]], axis=-1)[order]
    if colors is None:
        base = np.tile([0.75, 0.75, 0.78], (len(f), 1))
    else:
        base = matplotlib.colormaps["magma_r"](np.clip(np.asarray(colors)[f].mean(axis=1), 0, 1) * 0.85)[:, :3]
    fc = (base * shade[:, None])[order]
    ax.add_collection(PolyCollection(xy, facecolors=fc, edgecolors="none", antialiased=False))
    ax.set_aspect("equal")
    ax.axis("off")


def plot_case(example: Example, path: Path, err_max: float = 5.0) -> None:
    """Source posed, target ground truth, and each prediction, front and side projections.

    Predictions are coloured by per-vertex error ``100 ||p_i - g_i|| / h`` on one fixed scale
    for all methods: light = 0, dark = ``err_max`` % of height or more.
    """
    plt = _plt()
    s = example.sample
    gt = np.asarray(s.tgt_posed, dtype=np.float64)
    h = float(np.ptp(np.asarray(s.tgt.rest)[:, 1]))
    panels = [("source posed", np.asarray(s.src_posed, np.float64), s.src.faces, None),
              ("target GT", gt, s.tgt.faces, None)]
    errs = {m: 100.0 * np.linalg.norm(v - gt, axis=1) / h for m, v in example.predictions.items()}
    vmax = float(err_max)
    for m, v in example.predictions.items():
        panels.append((f"{m}\nPMD {errs[m].mean():.2f}", v, s.tgt.faces, errs[m] / vmax))
    allv = np.concatenate([p[1] for p in panels])
    lo, hi = allv.min(axis=0) - 0.03, allv.max(axis=0) + 0.03
    fig, axes = plt.subplots(2, len(panels), figsize=(2.3 * len(panels), 5.6), dpi=110, squeeze=False)
    for j, (title, v, f, c) in enumerate(panels):
        for i, view in enumerate(_VIEWS):
            ax = axes[i, j]
            _draw_mesh(ax, v, f, view, c)
            sx, ssign = _VIEWS[view][:2]
            xr = sorted([ssign * lo[sx], ssign * hi[sx]])
            ax.set_xlim(*xr)
            ax.set_ylim(lo[1], hi[1])
            if i == 0:
                ax.set_title(title, fontsize=9)
        axes[0, 0].text(0.0, 1.0, "front", transform=axes[0, 0].transAxes, fontsize=8, va="top")
        axes[1, 0].text(0.0, 1.0, "side", transform=axes[1, 0].transAxes, fontsize=8, va="top")
    case = s.meta.get("id", "")
    fig.suptitle(f"{example.dataset}: {s.src.name} → {s.tgt.name} {case}  "
                 f"(colour = vertex error, light = 0, dark ≥ {vmax:g}% of height)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def write_report(res: Results, out_dir) -> dict[str, Path]:
    """Write results.json, results.md and the PNGs into ``out_dir`` (created). Returns name -> path."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths: dict[str, Path] = {}
    images: dict[str, list[str]] = {}
    for d in res.datasets:
        if not res.table(d) or not any(r["count"] for r in res.table(d)):
            continue
        tag = _safe(d)
        files = [f"pmd_{tag}.png", f"hist_{tag}.png"]
        plot_pmd_bars(res, d, out / files[0])
        plot_pmd_hist(res, d, out / files[1])
        if d in res.examples and res.examples[d].predictions:
            files.append(f"case_{tag}.png")
            plot_case(res.examples[d], out / files[-1])
        images[d] = files
        for fn in files:
            paths[fn] = out / fn
    write_atomic(out / "results.json", json.dumps(results_dict(res), indent=1))
    write_atomic(out / "results.md", markdown_report(res, images))
    paths["results.json"] = out / "results.json"
    paths["results.md"] = out / "results.md"
    return paths
