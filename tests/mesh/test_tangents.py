"""MikkTSpace tangent frames on surfaces whose frames are known (Blender's are the oracle in
tests/interop/test_tangent_oracle.py)."""

from __future__ import annotations

import numpy as np
import trimesh

from magicclay.mesh.tangents import corner_tangents


def grid(n: int = 4) -> tuple[np.ndarray, np.ndarray]:
    xs, ys = np.meshgrid(np.arange(n + 1.0), np.arange(n + 1.0))
    points = np.stack([xs.ravel(), ys.ravel(), np.zeros(xs.size)], axis=1)
    a = (np.arange(n)[:, None] * (n + 1) + np.arange(n)).ravel()
    faces = np.concatenate([np.stack([a, a + 1, a + n + 2], 1), np.stack([a, a + n + 2, a + n + 1], 1)])
    return points, faces


def frames(points: np.ndarray, faces: np.ndarray, uv: np.ndarray, normals: np.ndarray | None = None):
    corner_normals = np.tile([0.0, 0.0, 1.0], (faces.size, 1)) if normals is None else normals
    return corner_tangents(points, faces, np.arange(faces.size).reshape(-1, 3), uv, corner_normals)


def test_a_plane_mapped_by_x_and_y_has_x_tangents_and_a_mirror_flips_them():
    points, faces = grid()
    corners = points[faces].reshape(-1, 3)
    tangents, signs = frames(points, faces, 0.1 * corners[:, :2])
    np.testing.assert_allclose(tangents, np.tile([1.0, 0.0, 0.0], (len(tangents), 1)), atol=1e-12)
    assert (signs == 1).all()
    tangents, signs = frames(points, faces, 0.1 * corners[:, :2] * [-1.0, 1.0])
    np.testing.assert_allclose(tangents, np.tile([-1.0, 0.0, 0.0], (len(tangents), 1)), atol=1e-12)
    assert (signs == -1).all()


def test_a_cylinder_mapped_by_angle_has_tangents_around_it():
    tube = trimesh.creation.cylinder(radius=1.0, height=2.0, sections=24)
    side = tube.faces[np.abs(tube.face_normals[:, 2]) < 0.5]
    corners = tube.vertices[side]
    angle = np.arctan2(corners[..., 1], corners[..., 0])
    wraps = np.ptp(angle, axis=1) > np.pi
    angle[wraps] = np.where(angle[wraps] < 0, angle[wraps] + 2 * np.pi, angle[wraps])
    uv = np.stack([angle, corners[..., 2]], axis=-1).reshape(-1, 2)
    radial = corners.reshape(-1, 3) * [1.0, 1.0, 0.0]
    normals = radial / np.linalg.norm(radial, axis=1, keepdims=True)
    tangents, signs = frames(tube.vertices, side, uv, normals)
    around = np.cross([0.0, 0.0, 1.0], normals)
    np.testing.assert_allclose(tangents, around, atol=1e-9)
    assert (signs == 1).all()


def test_a_triangle_without_uv_area_takes_the_frame_of_its_corner_s_neighbours():
    points, faces = grid()
    uv = 0.1 * points[faces].reshape(-1, 3)[:, :2]
    uv[0:3] = uv[0]  # the first triangle's uv collapses to a point
    tangents, signs = frames(points, faces, uv)
    np.testing.assert_allclose(tangents[0], [1.0, 0.0, 0.0], atol=1e-12)
    assert signs[0] == 1


def test_frames_are_unit_and_normal_to_bent_normals():
    points, faces = grid()
    rng = np.random.default_rng(0)
    normals = np.tile([0.0, 0.0, 1.0], (faces.size, 1)) + 0.3 * rng.standard_normal((faces.size, 3))
    tangents, _ = frames(points, faces, rng.random((faces.size, 2)), normals)
    unit_normals = normals / np.linalg.norm(normals, axis=1, keepdims=True)
    np.testing.assert_allclose(np.linalg.norm(tangents, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose((tangents * unit_normals).sum(axis=1), 0.0, atol=1e-12)
