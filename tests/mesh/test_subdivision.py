"""Subdivision stencils: properties any Catmull–Clark refinement has (OpenSubdiv's own answers are
in tests/interop/test_subdivision_oracle.py)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from magicclay.mesh.subdivision import (
    BILINEAR,
    EDGE_ONLY,
    SubdivisionRules,
    TopologyError,
    refine,
    refine_face_varying,
)


def grid(n: int, bumps: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(points ((n+1)², 3), counts, indices) of an n × n grid of unit quads, z = bumps."""
    xs, ys = np.meshgrid(np.arange(n + 1.0), np.arange(n + 1.0))
    z = np.zeros(xs.size) if bumps is None else bumps
    points = np.stack([xs.ravel(), ys.ravel(), z], axis=1)
    quads = [[r * (n + 1) + c, r * (n + 1) + c + 1, (r + 1) * (n + 1) + c + 1, (r + 1) * (n + 1) + c]
             for r in range(n) for c in range(n)]
    return points, np.full(n * n, 4), np.asarray(quads).ravel()


def bspline(t: float) -> np.ndarray:
    """Uniform cubic B-spline basis weights of the four control points around parameter t in [0, 1]."""
    return np.array([(1 - t) ** 3, 3 * t**3 - 6 * t**2 + 4, -3 * t**3 + 3 * t**2 + 3 * t + 1, t**3]) / 6.0


@pytest.mark.parametrize("limit", [True, False])
def test_rows_are_affine_combinations(limit):
    points, counts, indices = grid(4, np.random.default_rng(0).normal(size=25))
    refined = refine(counts, indices, len(points), SubdivisionRules(), 2, limit)
    assert np.allclose(refined.stencil.sum(axis=1), 1.0)
    assert refined.quads.shape == (16 * 16, 4)
    assert (np.bincount(refined.quad_face) == 16).all()


def test_regular_interior_is_the_bicubic_bspline():
    """Inside a regular grid the limit surface is the uniform bicubic B-spline of the cage."""
    bumps = np.random.default_rng(1).normal(size=49)
    points, counts, indices = grid(6, bumps)
    refined = refine(counts, indices, len(points), SubdivisionRules(), 2)
    limit = refined.stencil @ points
    height = bumps.reshape(7, 7)
    for x, y in [(3.0, 3.0), (2.5, 3.25), (3.75, 2.5)]:
        i, j = int(np.floor(x)), int(np.floor(y))
        wx, wy = bspline(x - i), bspline(y - j)
        expected = wy @ height[j - 1: j + 3, i - 1: i + 3] @ wx
        found = limit[np.argmin(np.linalg.norm(limit[:, :2] - [x, y], axis=1))]
        assert np.allclose(found[:2], [x, y]) and found[2] == pytest.approx(expected, abs=1e-12)


def test_planar_cage_stays_planar_and_bilinear_interpolates():
    points, counts, indices = grid(3)
    for rules in (SubdivisionRules(), SubdivisionRules(scheme=BILINEAR)):
        refined = refine(counts, indices, len(points), rules, 3)
        assert np.abs((refined.stencil @ points)[:, 2]).max() == 0.0
    bilinear = refine(counts, indices, len(points), SubdivisionRules(scheme=BILINEAR), 2).stencil @ points
    assert np.allclose(np.sort(np.unique(bilinear[:, 0])), np.arange(13) / 4.0)


def test_an_infinitely_sharp_boundary_is_its_cubic_curve():
    """The boundary of an open cage is the cubic B-spline of its boundary points (edgeOnly)."""
    points, counts, indices = grid(4, np.random.default_rng(2).normal(size=25))
    refined = refine(counts, indices, len(points), SubdivisionRules(interpolate_boundary=EDGE_ONLY), 2)
    limit = refined.stencil @ points
    row = points[:5, 2]
    on_edge = limit[np.abs(limit[:, 1]) < 1e-12]
    for x in (1.0, 1.5, 2.25):
        expected = bspline(x - int(x)) @ row[int(x) - 1: int(x) + 3]
        assert on_edge[np.argmin(np.abs(on_edge[:, 0] - x)), 2] == pytest.approx(expected, abs=1e-12)


def test_holes_are_left_out_but_shape_their_neighbours():
    points, counts, indices = grid(3, np.random.default_rng(3).normal(size=16))
    whole = refine(counts, indices, len(points), SubdivisionRules(), 2)
    holed = refine(counts, indices, len(points), SubdivisionRules(holes=np.array([4])), 2)
    assert len(holed.quads) == len(whole.quads) - 16 and 4 not in holed.quad_face
    assert (holed.stencil != whole.stencil).nnz == 0


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 24), st.sampled_from([0.0, 0.5, 1.0, 3.0, 10.0]))
def test_stencils_reach_two_rings(point, sharpness):
    """A cage point moves the limit surface of the faces around it and their neighbours only: the
    refined points of faces two rings away keep their bits."""
    points, counts, indices = grid(4, np.random.default_rng(4).normal(size=25))
    rules = SubdivisionRules(crease_edges=np.array([[6, 7], [7, 8]]), crease_sharpness=np.array([sharpness, sharpness]))
    refined = refine(counts, indices, len(points), rules, 2)
    moved = points.copy()
    moved[point] += 0.3
    changed = np.flatnonzero(np.any(refined.stencil @ moved != refined.stencil @ points, axis=1))
    faces = indices.reshape(-1, 4)
    near = np.flatnonzero(np.isin(faces, point).any(axis=1))
    ring = np.flatnonzero(np.isin(faces, faces[near]).any(axis=1))
    reach = np.unique(refined.quads[np.isin(refined.quad_face, ring)])
    assert np.isin(changed, reach).all()


def test_face_varying_without_seams_refines_as_the_points():
    points, counts, indices = grid(3, np.random.default_rng(5).normal(size=16))
    for mode in ("none", "cornersOnly", "cornersPlus1", "boundaries"):
        rules = SubdivisionRules(face_varying=mode, interpolate_boundary=EDGE_ONLY if mode == "none" else "edgeAndCorner")
        vertex = refine(counts, indices, len(points), rules, 2)
        varying = refine_face_varying(counts, indices, len(points), indices, len(points), rules, 2)
        if mode == "boundaries":  # pinned boundary: linear along it, smooth inside
            assert not np.allclose((varying.stencil @ points)[varying.quads], (vertex.stencil @ points)[vertex.quads])
            continue
        assert np.allclose((varying.stencil @ points)[varying.quads], (vertex.stencil @ points)[vertex.quads])


def test_bad_topology_is_refused():
    points, counts, indices = grid(1)
    fin = np.concatenate([indices, [0, 1, 2]])
    with pytest.raises(TopologyError, match="non-manifold"):
        refine(np.array([4, 3, 3]), np.concatenate([fin, [1, 0, 3]]), 4, SubdivisionRules(), 1)
    with pytest.raises(TopologyError, match="not an edge"):
        refine(counts, indices, len(points), SubdivisionRules(crease_edges=np.array([[0, 3]]), crease_sharpness=np.array([1.0])), 1)
