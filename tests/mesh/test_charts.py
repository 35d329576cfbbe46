"""UV charts: LSCM on disks, cuts at creases and across tubes, no flipped or degenerate uv."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from magicclay.mesh.charts import MAX_AREA_DISTORTION, lscm, patch_charts, uv_stretch


def signed_areas(uv: np.ndarray) -> np.ndarray:
    a, b = uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0]
    return 0.5 * (a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0])


def check_charts(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    chart, uv = patch_charts(points, triangles)
    assert (chart >= 0).all() and (signed_areas(uv) > 0).all(), "every triangle mapped, none flipped"
    for label in np.unique(chart):
        faces = chart == label
        area_3d = trimesh.triangles.area(points[triangles[faces]])
        scale = signed_areas(uv[faces]) / area_3d
        if faces.sum() > 8:
            low, high = np.percentile(scale, (5, 95))
            assert high <= MAX_AREA_DISTORTION * low
    return chart


def test_lscm_of_a_flat_patch_is_a_similarity():
    grid = trimesh.creation.box().subdivide().subdivide()
    top = grid.triangles_center[:, 2] > 0.49
    points, triangles = np.asarray(grid.vertices), np.asarray(grid.faces)[top]
    uv = lscm(points, triangles)
    assert uv_stretch(points[triangles], uv) == pytest.approx(1.0, abs=1e-6)


def test_a_hemisphere_is_one_or_two_charts():
    sphere = trimesh.creation.icosphere(subdivisions=3)
    cap = sphere.triangles_center[:, 2] > 0.0
    chart = check_charts(np.asarray(sphere.vertices), np.asarray(sphere.faces)[cap])
    assert len(np.unique(chart)) <= 2


def test_a_box_is_cut_at_its_creases():
    box = trimesh.creation.box().subdivide()
    chart = check_charts(np.asarray(box.vertices), np.asarray(box.faces))
    assert len(np.unique(chart)) == 6
    normals = box.face_normals
    for label in np.unique(chart):
        assert np.allclose(normals[chart == label], normals[chart == label][0]), "one side per chart"


def test_a_tube_is_cut_lengthwise_into_disks():
    tube = trimesh.creation.cylinder(radius=1.0, height=9.0, sections=16)
    tube.merge_vertices()
    side = np.abs(tube.face_normals[:, 2]) < 0.5
    chart = check_charts(np.asarray(tube.vertices), np.asarray(tube.faces)[side])
    assert len(np.unique(chart)) == 2


def open_cone() -> tuple[np.ndarray, np.ndarray]:
    """A tall cone without its base: a disk whose apex no uncut conformal map flattens."""
    cone = trimesh.creation.cone(radius=0.2, height=2.0, sections=32)
    side = cone.face_normals[:, 2] > -0.5
    return np.asarray(cone.vertices), np.asarray(cone.faces)[side]


def test_a_horn_is_one_chart_seamed_along_its_side():
    points, triangles = open_cone()
    chart = check_charts(points, triangles)
    _, uv = patch_charts(points, triangles)
    assert len(np.unique(chart)) == 1
    assert uv_stretch(points[triangles], uv, percentile=100) < 1.05, "a seamed cone develops flat"


def horn_on_a_dome(sections: int = 32, dome_rings: int = 8, horn_rings: int = 12, radius: float = 0.15,
                   height: float = 1.5, lean: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """A unit dome (z = 1 - r²) with a thin horn grown from its top, leaning `lean` sideways
    per unit of height: a head's edited region after a horn grew on it."""
    angle = 2 * np.pi * np.arange(sections) / sections
    ring = np.stack([np.cos(angle), np.sin(angle), np.zeros(sections)], axis=1)
    rings = [ring * [r, r, 0] + [0, 0, 1 - r * r] for r in np.linspace(1.0, radius, dome_rings)]
    base = 1 - radius * radius
    steps = np.linspace(0.0, 1.0, horn_rings + 1)[1:-1]
    rings += [ring * [radius * (1 - s), radius * (1 - s), 0] + [lean * height * s, 0, base + height * s] for s in steps]
    points = np.concatenate(rings + [[[lean * height, 0.0, base + height]]])
    a = np.arange(len(rings) - 1)[:, None] * sections + np.arange(sections)
    b = np.arange(len(rings) - 1)[:, None] * sections + (np.arange(sections) + 1) % sections
    last = (len(rings) - 1) * sections + np.arange(sections)
    apex = np.full(sections, len(points) - 1)
    triangles = np.concatenate([np.stack([a, b, b + sections], -1).reshape(-1, 3), np.stack([a, b + sections, a + sections], -1).reshape(-1, 3),
                                np.stack([last, (last + 1 - last[0]) % sections + last[0], apex], -1)])
    return points, triangles


def test_a_horn_grown_on_a_dome_is_cut_where_the_seamed_pieces_map():
    """The plane cuts are ranked by the maps their pieces get once seamed: ranked by their
    seamless maps, this patch broke into 7 charts."""
    chart = check_charts(*horn_on_a_dome())
    assert len(np.unique(chart)) <= 3


def test_a_closed_surface_pinched_to_pass_the_disk_test_still_maps():
    """A horn torus (tube radius = ring radius) meets itself at its centre: one vertex there
    gives a closed surface with the Euler characteristic of a disk and no boundary to seam to."""
    steps = 24
    angle = 2 * np.pi * np.arange(steps) / steps
    u, v = np.meshgrid(angle, angle, indexing="ij")
    points = np.stack([(1 + np.cos(v)) * np.cos(u), (1 + np.cos(v)) * np.sin(u), np.sin(v)], axis=-1).reshape(-1, 3)
    ids = np.arange(steps * steps).reshape(steps, steps)
    ids[:, steps // 2] = ids[0, steps // 2]  # v = pi: every ring meets at the origin
    a, b = ids, np.roll(ids, -1, axis=0)
    c, d = np.roll(b, -1, axis=1), np.roll(a, -1, axis=1)
    triangles = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    triangles = triangles[(triangles[:, 0] != triangles[:, 1]) & (triangles[:, 1] != triangles[:, 2]) & (triangles[:, 0] != triangles[:, 2])]
    chart, uv = patch_charts(points, triangles)
    assert (chart >= 0).all() and (signed_areas(uv) > 0).all()


def test_a_crumpled_scrap_still_maps_without_overlap():
    """A piece too small to split whose projection folds: each triangle becomes its own chart."""
    points = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0.2, 0.2, -1.0], [1, 1, 0.1]], dtype=float)
    triangles = np.array([[0, 1, 2], [1, 0, 3], [1, 4, 2]])
    chart, uv = patch_charts(points, triangles)
    assert (signed_areas(uv) > 0).all()
    shared = {}
    for face, corners in enumerate(triangles):
        for k, point in enumerate(corners):
            key = (chart[face], point)
            assert np.allclose(shared.setdefault(key, uv[face, k]), uv[face, k]), "one uv per point within a chart"
