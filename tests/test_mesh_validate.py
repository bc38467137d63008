"""Validation: fatal mesh problems raise InputError naming the file; fixable ones warn."""

from __future__ import annotations

import numpy as np
import pytest

from sfpt_warp.errors import InputError
from sfpt_warp.mesh import check_mesh, check_pair, drop_degenerate_faces
from sfpt_warp.mesh.validate import connected_component_labels, degenerate_faces

V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0.0]])
F = np.array([[0, 1, 2], [2, 1, 3]])


def test_clean_mesh_has_no_warnings():
    assert check_mesh(V, F, path="ok.obj") == []


@pytest.mark.parametrize("v,f,match", [
    (np.zeros((0, 3)), np.zeros((0, 3), int), "empty"),
    (V, np.zeros((0, 3), int), "no faces"),
    (np.where(np.arange(12).reshape(4, 3) == 4, np.nan, V), F, "NaN or Inf .*vertex 1"),
    (np.where(np.arange(12).reshape(4, 3) == 11, np.inf, V), F, "NaN or Inf .*vertex 3"),
    (V, np.array([[0, 1, 4]]), "face index 4 is out of range for 4 vertices"),
    (V, np.array([[0, -1, 2]]), "face index -1 is out of range"),
    (V[:, :2], F, r"\(N, 3\)"),
    (V, np.array([[0, 1, 2, 3]]), r"\(F, 3\)"),
    (V, np.array([[0.5, 1, 2]]), "integers"),
])
def test_fatal_problems_raise_naming_the_file(v, f, match):
    with pytest.raises(InputError, match=match) as e:
        check_mesh(v, f, path="chars/hero.glb", name="target")
    assert str(e.value).startswith("chars/hero.glb: ")
    assert e.value.path == "chars/hero.glb"


def test_degenerate_faces_warn_and_are_dropped():
    f = np.array([[0, 1, 2], [2, 1, 3], [1, 1, 2], [0, 1, 0]])
    v = np.vstack([V, [[2, 0, 0], [3, 0, 0], [4, 0, 0]]])  # 4, 5, 6: collinear
    f = np.vstack([f, [[4, 5, 6]]])
    np.testing.assert_array_equal(degenerate_faces(v, f), [False, False, True, True, True])
    w = check_mesh(v, f)
    assert any("3 of 5 faces are degenerate" in x for x in w)
    assert any("3 of 7 vertices are not used" in x for x in w)  # 4, 5, 6 only in degenerate faces
    np.testing.assert_array_equal(drop_degenerate_faces(v, f), [[0, 1, 2], [2, 1, 3]])


def test_components_unreferenced_and_scale_warnings():
    v2 = np.vstack([V, V + [5, 0, 0], [[9, 9, 9]]])
    f2 = np.vstack([F, F + 4])
    w = check_mesh(v2, f2, name="source")
    assert any("the source mesh has 2 connected components" in x and "the largest holds 50 %" in x for x in w)
    assert any("1 of 9 vertices are not used" in x for x in w)
    n, lab = connected_component_labels(len(v2), f2)
    assert n == 3 and len(set(lab[:4])) == 1 and lab[0] != lab[4] != lab[8]
    assert any("units tall" in x and "up axis" in x for x in check_mesh(V * 1e-5, F))
    assert any("unusually large" in x for x in check_mesh(V * 1e5, F))
    flat = np.array([[0, 0, 0], [1, 0, 0], [0, 0, 1.0]])  # Z-up file read as Y-up: zero height
    assert any("up axis" in x for x in check_mesh(flat, [[0, 1, 2]]))


def test_check_pair():
    check_pair(V, V + 1, path="clip.glb")
    with pytest.raises(InputError, match="clip.glb: the posed source has 3 vertices but its rest "
                                         "mesh has 4"):
        check_pair(V, V[:3], path="clip.glb")
    with pytest.raises(InputError, match="NaN"):
        check_pair(V, np.full((4, 3), np.nan))
    with pytest.raises(InputError, match=r"\(N, 3\)"):
        check_pair(V, V.reshape(-1))


def test_seams_split_by_duplicated_vertices_are_one_piece():
    """A surface cut along a seam into islands of duplicated vertices (what UV seams do to a game
    asset) is one piece once coincident vertices merge: no components warning; a real second
    piece still warns."""
    import trimesh

    m = trimesh.creation.icosphere(2)
    v, f = np.asarray(m.vertices), np.asarray(m.faces)
    top = v[f].mean(1)[:, 1] > 0  # the upper faces get their own copies of their corners
    v2 = np.vstack([v, v])
    f2 = np.where(top[:, None], f + len(v), f)
    assert connected_component_labels(len(v2), f2)[0] > 1  # apart before merging
    assert not any("connected components" in x for x in check_mesh(v2, f2))
    w = check_mesh(np.vstack([v2, v * 0.1 + 3]), np.vstack([f2, f + 2 * len(v)]))
    assert any("2 connected components" in x and "the largest holds 50 %" in x for x in w), w
