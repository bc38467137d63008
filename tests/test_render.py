"""Offscreen previews: PNG size, orientation of the views, depth test, coverage, part palette."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from sfpt_warp.errors import InputError
from sfpt_warp.render import PART_PALETTE, part_colors, rasterize, render_views


def quad(x0, x1, y0, y1, z):
    """Axis-aligned square in the plane z = const: (4, 3) vertices, (2, 3) faces (CCW from +Z)."""
    v = np.array([[x0, y0, z], [x1, y0, z], [x1, y1, z], [x0, y1, z]], dtype=np.float64)
    return v, np.array([[0, 1, 2], [0, 2, 3]])


def merge(*parts):
    vs, fs, off = [], [], 0
    for v, f in parts:
        vs.append(v)
        fs.append(f + off)
        off += len(v)
    return np.concatenate(vs), np.concatenate(fs)


def box(lo, hi):
    """Closed axis-aligned box: (8, 3) vertices, (12, 3) faces."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    v = np.array([[hi[i] if (c >> i) & 1 else lo[i] for i in range(3)] for c in range(8)])
    f = np.array([[0, 2, 1], [1, 2, 3], [4, 5, 6], [5, 7, 6], [0, 1, 4], [1, 5, 4],
                  [2, 6, 3], [3, 6, 7], [0, 4, 2], [2, 4, 6], [1, 3, 5], [3, 7, 5]])
    return v, f


def sphere(n_sub=4):
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=n_sub)
    return np.asarray(m.vertices), np.asarray(m.faces)


def test_png_size_and_content(tmp_path):
    v, f = sphere(3)
    out = tmp_path / "sub" / "grid.png"
    img = render_views([(v, f, None, "a"), (v * 0.5, f, None, "b")], out, views=("front", "side"), size=(120, 100))
    assert out.exists()
    with Image.open(out) as png:
        assert png.size == (240, 200) and png.mode == "RGB"
        arr = np.asarray(png)
    np.testing.assert_array_equal(arr, img)
    for r in range(2):
        for c in range(2):
            panel = arr[r * 100 + 20:(r + 1) * 100, c * 120:(c + 1) * 120]  # below the title band
            assert (panel != 255).any(axis=-1).sum() > 100
    # same scale: the half-size sphere covers about a quarter of the pixels
    a = (arr[120:200, :120] != 255).any(-1).sum()
    b = (arr[120:200, 120:] != 255).any(-1).sum()
    assert 0.2 < b / a < 0.3


def _centroid(mask):
    ys, xs = np.nonzero(mask)
    return xs.mean(), ys.mean()


def test_front_and_side_orientation():
    red, blue, green = (1.0, 0.0, 0.0), (0.0, 0.0, 1.0), (0.0, 1.0, 0.0)
    # red box at +X (character's left), blue box at +Y (up), green box at +Z (front)
    parts = [box((0.6, -0.1, -0.1), (0.8, 0.1, 0.1)), box((-0.1, 0.6, -0.1), (0.1, 0.8, 0.1)),
             box((-0.1, -0.1, 0.6), (0.1, 0.1, 0.8)), box((-0.2, -0.2, -0.2), (0.2, 0.2, 0.2))]
    v, f = merge(*parts)
    col = np.concatenate([np.tile(c, (8, 1)) for c in (red, blue, green, (0.5, 0.5, 0.5))])
    size = (200, 200)

    def colour_mask(rgb, mask, channel):
        return mask & (rgb[..., channel] > 0.2) & (rgb.sum(-1) - rgb[..., channel] < 0.05)

    rgb, mask = rasterize(v, f, col, "front", size, (0.0, 0.0), 100.0)
    cx, cy = _centroid(mask)
    rx, _ = _centroid(colour_mask(rgb, mask, 0))
    _, by = _centroid(colour_mask(rgb, mask, 2))
    assert rx > cx + 50  # +X is on the image's right in the front view
    assert by < cy - 50  # +Y is up (smaller row index)
    assert colour_mask(rgb, mask, 1).sum() > 0  # the front box faces the camera

    rgb, mask = rasterize(v, f, col, "side", size, (0.0, 0.0), 100.0)
    gx, _ = _centroid(colour_mask(rgb, mask, 1))
    assert gx > 100 + 50  # side view: the character faces right
    assert colour_mask(rgb, mask, 0).sum() == 0  # the +X box is hidden behind the body


def test_depth_test_and_coverage():
    near, far = quad(-0.5, 0.5, -0.5, 0.5, 0.5), quad(-0.5, 0.5, -0.5, 0.5, 0.0)
    v, f = merge(near, far)
    col = np.array([[0, 0, 1.0]] * 4 + [[1.0, 0, 0]] * 4)
    rgb, mask = rasterize(v, f, col, "front", (100, 100), (0.0, 0.0), 80.0)
    # an 80 × 80 pixel square, without cracks along the shared diagonal
    assert mask.sum() == 80 * 80
    assert mask[10:90, 10:90].all()
    assert (rgb[mask][:, 2] > 0).all() and (rgb[mask][:, 0] == 0).all()  # the near (blue) quad wins
    rgb, mask = rasterize(v, f, col, "back", (100, 100), (0.0, 0.0), 80.0)
    assert (rgb[mask][:, 0] > 0).all() and (rgb[mask][:, 2] == 0).all()  # from behind: red
    # Lambert: a quad facing the light direction is brighter than one seen edge-on-ish
    tilted = quad(-0.5, 0.5, -0.5, 0.5, 0.0)[0] @ np.array([[0.3, 0, 0.95], [0, 1, 0], [-0.95, 0, 0.3]]).T
    rgb_t, m_t = rasterize(tilted, far[1], (1.0, 1.0, 1.0), "front", (100, 100), (0.0, 0.0), 80.0)
    rgb_f, m_f = rasterize(far[0], far[1], (1.0, 1.0, 1.0), "front", (100, 100), (0.0, 0.0), 80.0)
    assert rgb_t[m_t].mean() < rgb_f[m_f].mean()


def test_palette_is_fixed_and_distinct():
    assert PART_PALETTE.shape == (40, 3)
    d = np.linalg.norm(PART_PALETTE[:, None] - PART_PALETTE[None], axis=-1)
    assert d[~np.eye(40, dtype=bool)].min() > 0.1
    w = np.zeros((5, 40))
    w[np.arange(5), [0, 7, 39, 3, 3]] = 1.0
    w += 0.001
    np.testing.assert_array_equal(part_colors(w), PART_PALETTE[[0, 7, 39, 3, 3]])
    labels = part_colors(np.array([2, -1]))
    np.testing.assert_array_equal(labels[0], PART_PALETTE[2])


def test_part_coloured_render_uses_palette(tmp_path):
    v, f = sphere(4)
    parts = np.digitize(v[:, 1], [-0.5, 0.0, 0.5]) * 10 + (v[:, 0] > 0)  # 8 bands/halves
    w = np.full((len(v), 40), 1e-3)
    w[np.arange(len(v)), parts] = 1.0
    img = render_views([(v, f, part_colors(w), "parts")], tmp_path / "p.png", views=("front",), size=160)
    band = max(12, 160 // 12)
    px = img[band:].reshape(-1, 3).astype(np.float64)
    px = px[(px != 255).any(-1)]
    # every mesh pixel is a palette colour times a shading factor (up to uint8 rounding)
    pal = PART_PALETTE.astype(np.float64) * 255
    s = (px @ pal.T) / (pal**2).sum(1)  # (P, 40) best scale per colour
    resid = np.abs(px[:, None] - s[..., None] * pal[None]).max(-1)
    best = resid.argmin(1)
    assert resid.min(1).max() < 2.5
    assert set(np.unique(best)) == set(np.unique(parts).tolist())


def test_bad_inputs():
    v, f = sphere(1)
    with pytest.raises(InputError, match="unknown view"):
        render_views([(v, f, None, "x")], None, views=("top-down",))
    with pytest.raises(InputError, match="NaN"):
        render_views([(v * np.nan, f, None, "x")], None)
    with pytest.raises(InputError, match="face indices"):
        render_views([(v, f + 1000, None, "x")], None)
    with pytest.raises(InputError, match="at least one mesh"):
        render_views([], None)


def test_torch_inputs_match_numpy():
    torch = pytest.importorskip("torch")
    v, f = sphere(2)
    col = part_colors(np.digitize(v[:, 0], [0.0]))
    a = render_views([(v, f, col, "np")], None, size=64)
    b = render_views([(torch.tensor(v, dtype=torch.float64), torch.tensor(f), torch.tensor(col), "np")], None, size=64)
    np.testing.assert_array_equal(a, b)


def test_long_titles_stay_in_their_panel():
    """A title wider than its panel is drawn smaller, then cut short (the view name kept), never
    into the next panel; a short one keeps the full size."""
    from PIL import Image, ImageDraw

    from sfpt_warp.render import _draw_titles, _fit_title, _font

    w, h, band = 160, 240, 30  # full size 21 px, then 16, then 12
    draw = ImageDraw.Draw(Image.new("RGB", (w, h)))
    long = "source, frame 13: round trip 2.4 % and much more text than fits"
    assert _fit_title(draw, "a", "front", w - 8, band) == ("a (front)", 21)
    text, px = _fit_title(draw, long, "front", w - 8, band)
    assert px == 12 and text.endswith("… (front)") and long.startswith(text[:-len("… (front)")])
    assert draw.textlength(text, font=_font(px)) <= w - 8
    mid = "round trip 2.4 % (x)"  # fits at a smaller size without cutting
    text, px = _fit_title(draw, mid, "front", 150, band)
    assert text == f"{mid} (front)" and px in (16, 12)
    blank = np.full((h, 2 * w, 3), 255, np.uint8)
    img = _draw_titles(blank.copy(), [long, ""], ["front"], w, h, band)
    ink = (img[:band + 6] != 255).any(-1)
    assert ink[:, :w].sum() > 50 and np.nonzero(ink[:, :w].any(0))[0].max() <= w - 4
    alone = _draw_titles(blank.copy(), ["", ""], ["front"], w, h, band)
    np.testing.assert_array_equal(img[:, w:], alone[:, w:])  # the next panel untouched
