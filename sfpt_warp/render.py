"""Offscreen previews: a small numpy z-buffer rasteriser with Lambert shading, written to PNG.

No display, no OpenGL: triangles are rasterised on the CPU (vectorised over each triangle's
pixel bounding box), depth-tested per pixel and flat-shaded with a two-sided Lambert term.
A grid of panels shows several meshes (columns: e.g. source, target, result) from several views
(rows: "front", "side", ...). Axes follow the project (+Y up, +Z front): the front view looks at
the character's face (+Z towards the camera, +X to the image's right).
"""

from __future__ import annotations

import colorsys
import functools
from pathlib import Path

import numpy as np

from sfpt_warp.errors import InputError

__all__ = ["PART_PALETTE", "VIEWS", "part_colors", "rasterize", "render_views"]


def _make_palette(n: int = 40) -> np.ndarray:
    """(n, 3) float32 fixed, distinct RGB colours: golden-ratio hues, cycling saturation and value
    (for n = 40 every pair is at least 0.17 apart in RGB)."""
    out = []
    for i in range(n):
        hue = (i * 0.618033988749895) % 1.0
        sat = (0.95, 0.7, 0.45)[i % 3]
        val = (0.95, 0.7)[i % 2]
        out.append(colorsys.hsv_to_rgb(hue, sat, val))
    return np.asarray(out, dtype=np.float32)


PART_PALETTE: np.ndarray = _make_palette(40)
"""(40, 3) float32 RGB in [0, 1]: the colour of part k is ``PART_PALETTE[k % 40]``."""

# camera frames: (right, up, towards the camera) in world coordinates, orthographic
VIEWS: dict[str, tuple[tuple[float, float, float], ...]] = {
    "front": ((1, 0, 0), (0, 1, 0), (0, 0, 1)),  # camera on +Z: the character faces the viewer
    "back": ((-1, 0, 0), (0, 1, 0), (0, 0, -1)),
    "side": ((0, 0, 1), (0, 1, 0), (-1, 0, 0)),  # camera on −X (character's right): faces right
    "left": ((0, 0, -1), (0, 1, 0), (1, 0, 0)),  # camera on +X (character's left): faces left
}
_LIGHT = np.array([-0.35, 0.5, 1.0]) / np.linalg.norm([-0.35, 0.5, 1.0])  # camera space
_AMBIENT = 0.25
_DEFAULT_COLOUR = (0.78, 0.78, 0.8)
_MAX_CANDIDATES = 2_000_000  # pixel candidates per rasterisation chunk (memory bound)


def part_colors(weights) -> np.ndarray:
    """(N, 3) float32 per-vertex colours: the palette colour of each vertex's largest weight.

    Args:
        weights: (N, K) skinning weights (or (N,) integer part labels; -1 = grey).
    """
    w = np.asarray(weights.detach().cpu() if hasattr(weights, "detach") else weights)
    labels = np.argmax(w, axis=1) if w.ndim == 2 else w.astype(np.int64)
    out = PART_PALETTE[np.mod(labels, len(PART_PALETTE))]
    if w.ndim == 1:
        out[labels < 0] = _DEFAULT_COLOUR
    return out


def _check_mesh(verts, faces, colors, title) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Validated float64 vertices (N, 3), int64 faces (F, 3) and float32 colours (N, 3)."""
    to_np = lambda x: x.detach().cpu().numpy() if hasattr(x, "detach") else np.asarray(x)  # noqa: E731
    v = to_np(verts).astype(np.float64)
    f = to_np(faces).astype(np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
        raise InputError(f"mesh {title!r}: vertices must have shape (N, 3), got {tuple(v.shape)}")
    if not np.all(np.isfinite(v)):
        raise InputError(f"mesh {title!r}: vertices contain NaN or infinite values")
    f = f.reshape(-1, 3) if f.size else np.zeros((0, 3), np.int64)
    if len(f) and (f.min() < 0 or f.max() >= len(v)):
        raise InputError(f"mesh {title!r}: face indices out of range [0, {len(v)})")
    if colors is None:
        c = np.tile(np.asarray(_DEFAULT_COLOUR, np.float32), (len(v), 1))
    else:
        c = to_np(colors)
        c = c.astype(np.float32) / 255.0 if c.dtype == np.uint8 else c.astype(np.float32)
        if c.shape == (3,):
            c = np.tile(c, (len(v), 1))
        if c.ndim != 2 or c.shape[0] != len(v) or c.shape[1] not in (3, 4):
            raise InputError(f"mesh {title!r}: colors must have shape ({len(v)}, 3), got {tuple(c.shape)}")
        c = np.clip(c[:, :3], 0.0, 1.0)
    return v, f, c


def _camera(view: str) -> np.ndarray:
    """(3, 3) world → camera rotation: rows are right, up, towards-camera."""
    if view not in VIEWS:
        raise InputError(f"unknown view {view!r}; choose from {sorted(VIEWS)}")
    return np.asarray(VIEWS[view], dtype=np.float64)


def rasterize(verts, faces, colors, view: str, size: tuple[int, int], centre, scale: float):
    """Render one mesh into an (H, W) panel, orthographic, z-buffered, flat Lambert shading.

    Args:
        verts: (N, 3) world positions; faces: (F, 3); colors: (N, 3) float in [0, 1] or None.
        view: a key of :data:`VIEWS`.
        size: (W, H) pixels.
        centre: (2,) camera-plane point (right, up) drawn at the panel's centre.
        scale: pixels per world unit.
    Returns:
        rgb (H, W, 3) float32 in [0, 1] (0 where empty), mask (H, W) bool (covered pixels).
        Each pixel takes the colour of the covering triangle's nearest vertex × its shading.
    """
    v, f, c = _check_mesh(verts, faces, colors, view)
    w_px, h_px = int(size[0]), int(size[1])
    cam = v @ _camera(view).T  # (N, 3): right, up, towards camera
    sx = w_px / 2 + (cam[:, 0] - centre[0]) * scale
    sy = h_px / 2 - (cam[:, 1] - centre[1]) * scale
    depth = cam[:, 2]  # larger = nearer

    zbuf = np.full(h_px * w_px, -np.inf)
    vert_id = np.full(h_px * w_px, -1, dtype=np.int64)
    face_id = np.full(h_px * w_px, -1, dtype=np.int64)
    if len(f):
        ax, bx, cx = sx[f[:, 0]], sx[f[:, 1]], sx[f[:, 2]]
        ay, by, cy = sy[f[:, 0]], sy[f[:, 1]], sy[f[:, 2]]
        denom = (by - cy) * (ax - cx) + (cx - bx) * (ay - cy)
        x0 = np.clip(np.ceil(np.minimum(np.minimum(ax, bx), cx) - 0.5), 0, w_px).astype(np.int64)
        x1 = np.clip(np.floor(np.maximum(np.maximum(ax, bx), cx) - 0.5), -1, w_px - 1).astype(np.int64)
        y0 = np.clip(np.ceil(np.minimum(np.minimum(ay, by), cy) - 0.5), 0, h_px).astype(np.int64)
        y1 = np.clip(np.floor(np.maximum(np.maximum(ay, by), cy) - 0.5), -1, h_px - 1).astype(np.int64)
        bw, bh = np.maximum(x1 - x0 + 1, 0), np.maximum(y1 - y0 + 1, 0)
        count = np.where(np.abs(denom) > 1e-12, bw * bh, 0)
        tris = np.flatnonzero(count)
        ends = np.cumsum(count[tris])
        start = 0
        while start < len(tris):
            base = ends[start - 1] if start else 0
            stop = max(int(np.searchsorted(ends, base + _MAX_CANDIDATES, side="right")), start + 1)
            chunk = tris[start:stop]
            _raster_chunk(chunk, count, x0, y0, bw, f, sx, sy, depth, denom, w_px, zbuf, vert_id, face_id)
            start = stop

    mask = face_id >= 0
    shade = _face_shading(cam, f)
    rgb = np.zeros((h_px * w_px, 3), dtype=np.float32)
    rgb[mask] = c[vert_id[mask]] * shade[face_id[mask], None]
    return rgb.reshape(h_px, w_px, 3), mask.reshape(h_px, w_px)


def _raster_chunk(tris, count, x0, y0, bw, f, sx, sy, depth, denom, w_px, zbuf, vert_id, face_id):
    """Rasterise triangles ``tris`` into the flat buffers (in place), keeping the nearest hit."""
    cnt = count[tris]
    tri = np.repeat(tris, cnt)
    local = np.arange(cnt.sum()) - np.repeat(np.cumsum(cnt) - cnt, cnt)
    px = x0[tri] + local % bw[tri]
    py = y0[tri] + local // bw[tri]
    fx, fy = px + 0.5, py + 0.5  # pixel centres
    ia, ib, ic = f[tri, 0], f[tri, 1], f[tri, 2]
    d = denom[tri]
    l0 = ((sy[ib] - sy[ic]) * (fx - sx[ic]) + (sx[ic] - sx[ib]) * (fy - sy[ic])) / d
    l1 = ((sy[ic] - sy[ia]) * (fx - sx[ic]) + (sx[ia] - sx[ic]) * (fy - sy[ic])) / d
    l2 = 1.0 - l0 - l1
    eps = -1e-9
    inside = (l0 >= eps) & (l1 >= eps) & (l2 >= eps)
    if not inside.any():
        return
    lam = np.stack([l0[inside], l1[inside], l2[inside]], axis=1)
    corners = np.stack([ia[inside], ib[inside], ic[inside]], axis=1)
    z = np.einsum("nk,nk->n", lam, depth[corners])
    pid = py[inside] * w_px + px[inside]
    order = np.lexsort((-z, pid))  # per pixel, nearest first
    pid, first = np.unique(pid[order], return_index=True)
    sel = order[first]
    better = z[sel] > zbuf[pid]
    pid, sel = pid[better], sel[better]
    zbuf[pid] = z[sel]
    face_id[pid] = tri[inside][sel]
    vert_id[pid] = corners[sel, np.argmax(lam[sel], axis=1)]


def _face_shading(cam: np.ndarray, f: np.ndarray) -> np.ndarray:
    """(F,) two-sided Lambert intensity in [ambient, 1] from camera-space face normals."""
    if not len(f):
        return np.zeros(0)
    n = np.cross(cam[f[:, 1]] - cam[f[:, 0]], cam[f[:, 2]] - cam[f[:, 0]])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    return _AMBIENT + (1.0 - _AMBIENT) * np.abs(n @ _LIGHT)


def render_views(
    meshes,
    path=None,
    views=("front", "side"),
    size: int | tuple[int, int] = 400,
    background=(1.0, 1.0, 1.0),
    same_scale: bool = True,
    fill: float = 0.85,
) -> np.ndarray:
    """Render meshes side by side (columns) from several views (rows) into one PNG.

    Args:
        meshes: list of ``(verts (N, 3), faces (F, 3), colors (N, 3) | None, title)``; colours
            float in [0, 1] or uint8 (e.g. :func:`part_colors`), None = light grey.
        path: PNG file to write (atomically, parent folders created); None = only return the image.
        views: keys of :data:`VIEWS`, one row each ("front": +Z towards the camera, +Y up;
            "side": seen from the character's right, facing right).
        size: panel size in pixels, W = H = size, or (W, H). The image is
            (len(views) · H) × (len(meshes) · W).
        background: RGB in [0, 1].
        same_scale: one pixels-per-unit for all panels (relative sizes are kept); else each
            mesh is fitted to its own panels.
        fill: fraction of the panel (below the title band) the largest extent occupies.
    Returns:
        (H_total, W_total, 3) uint8 image.
    """
    if not meshes:
        raise InputError("render_views needs at least one mesh")
    if isinstance(views, str):
        views = (views,)
    cams = [_camera(vw) for vw in views]
    w_px, h_px = (size, size) if np.isscalar(size) else (int(size[0]), int(size[1]))
    if w_px < 8 or h_px < 8:
        raise InputError(f"panel size must be at least 8 pixels, got {(w_px, h_px)}")
    checked = [(*_check_mesh(m[0], m[1], m[2] if len(m) > 2 else None, m[3] if len(m) > 3 else str(i)),
                str(m[3]) if len(m) > 3 else "") for i, m in enumerate(meshes)]
    title_band = max(12, h_px // 12)
    avail_w, avail_h = fill * w_px, fill * (h_px - title_band)

    # per (mesh, view): projected bbox centre and extent → scale (pixels per world unit)
    boxes = [[_projected_box(v, cam) for cam in cams] for v, *_ in checked]
    fit = np.array([[max(ext[0] / avail_w, ext[1] / avail_h, 1e-12) for _, ext in row] for row in boxes])
    scales = np.full(fit.shape, 1.0 / fit.max()) if same_scale else 1.0 / fit.max(axis=1, keepdims=True) * np.ones_like(fit)

    bg = np.asarray(background, dtype=np.float32)
    image = np.empty((len(views) * h_px, len(checked) * w_px, 3), dtype=np.float32)
    for r, vw in enumerate(views):
        for col, (v, f, c, _title) in enumerate(checked):
            mid, _ = boxes[col][r]
            centre = (mid[0], mid[1] + title_band / 2 / scales[col, r])  # shift below the title
            rgb, mask = rasterize(v, f, c, vw, (w_px, h_px), centre, scales[col, r])
            rgb[~mask] = bg
            image[r * h_px:(r + 1) * h_px, col * w_px:(col + 1) * w_px] = rgb
    out = (np.clip(image, 0, 1) * 255 + 0.5).astype(np.uint8)
    out = _draw_titles(out, [t for *_, t in checked], views, w_px, h_px, title_band)
    if path is not None:
        from PIL import Image

        from sfpt_warp.atomic import atomic_path

        with atomic_path(Path(path)) as tmp:  # parent folders created; no half-written PNG
            Image.fromarray(out).save(tmp, format="PNG")
    return out


def _projected_box(v: np.ndarray, cam: np.ndarray):
    """Camera-plane (right, up) bbox centre (2,) and extent (2,) of vertices (N, 3)."""
    p = v @ cam[:2].T
    lo, hi = p.min(axis=0), p.max(axis=0)
    return (lo + hi) / 2, hi - lo


@functools.lru_cache(maxsize=16)
def _font(px: int):
    """Pillow's default font at ``px`` pixels (loaded once per size)."""
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=px)
    except TypeError:  # Pillow < 10.1: fixed bitmap font
        return ImageFont.load_default()


def _fit_title(draw, title: str, view: str, room: int, band: int):
    """(text, font size) of "title (view)" that fits ``room`` pixels: the largest of 100 / 80 /
    60 % of the band's size (at least 8 px) at which it fits, then the title cut short with "…"
    (the view name kept)."""
    full = max(8, int(band * 0.7))
    text = f"{title} ({view})" if title else view
    for px in sorted({full, max(8, int(full * 0.8)), max(8, int(full * 0.6))}, reverse=True):
        if draw.textlength(text, font=_font(px)) <= room:
            return text, px
    head = str(title)
    while head and draw.textlength(text, font=_font(px)) > room:
        head = head[:-1]
        text = f"{head}… ({view})"
    return text, px


def _draw_titles(img: np.ndarray, titles, views, w_px: int, h_px: int, band: int) -> np.ndarray:
    """Write "title (view)" at the top-left of each panel, in dark grey, inside the panel
    (:func:`_fit_title`: smaller, then cut short, where it is too wide)."""
    from PIL import Image, ImageDraw

    pil = Image.fromarray(img)
    draw = ImageDraw.Draw(pil)
    for r, vw in enumerate(views):
        for col, title in enumerate(titles):
            text, px = _fit_title(draw, title, vw, w_px - 8, band)  # 4 px margin either side
            draw.text((col * w_px + 4, r * h_px + 2), text, fill=(40, 40, 40), font=_font(px))
    return np.asarray(pil)
