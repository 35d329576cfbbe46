"""Our MikkTSpace tangents against Blender's (`Mesh.calc_tangents`, the reference
implementation), on a jittered sphere band whose uv wraps around it and is mirrored on one part."""

from __future__ import annotations

import subprocess

import numpy as np
import pytest
import trimesh

from magicclay.mesh.tangents import corner_tangents
from tests.interop.test_blender_import import BLENDER_PYTHON, PROBE_TIMEOUT_S, REPO_ROOT

pytestmark = pytest.mark.skipif(not BLENDER_PYTHON.exists(), reason=f"no Blender venv at {BLENDER_PYTHON}: `make test` builds it")

ORACLE = REPO_ROOT / "pipelines" / "blender" / "tangents.py"
# Blender stores custom normals compressed: its frames are built on normals within ~1e-3.
ANGLE_TOLERANCE_DEG = 0.1


def sphere_band() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(points, faces, uv per corner, smooth normals per corner): an icosphere's band away from
    the poles (where a longitude map has no direction), jittered, u the longitude (a seam where
    it wraps), v the height, u mirrored on the lower part."""
    sphere = trimesh.creation.icosphere(subdivisions=3)
    points = sphere.vertices + 0.02 * np.random.default_rng(0).standard_normal(sphere.vertices.shape)
    band = sphere.faces[np.abs(sphere.vertices[sphere.faces, 2]).max(axis=1) < 0.8]
    used, faces = np.unique(band, return_inverse=True)
    points, faces = points[used], faces.reshape(-1, 3)
    corners = points[faces]
    u = np.arctan2(corners[..., 1], corners[..., 0])
    wraps = np.ptp(u, axis=1) > np.pi
    u[wraps] = np.where(u[wraps] < 0, u[wraps] + 2 * np.pi, u[wraps])
    u[corners[..., 2].mean(axis=1) < -0.3] *= -1
    uv = np.stack([u, corners[..., 2]], axis=-1).reshape(-1, 2)
    normals = trimesh.Trimesh(points, faces, process=False).vertex_normals[faces].reshape(-1, 3)
    return points, faces, uv, normals


def test_tangents_match_blender_s(tmp_path):
    points, faces, uv, normals = sphere_band()
    np.savez(tmp_path / "in.npz", points=points, faces=faces, uv=uv, normals=normals)
    subprocess.run([str(BLENDER_PYTHON), str(ORACLE), str(tmp_path / "in.npz"), str(tmp_path / "out.npz")],
                   check=True, timeout=PROBE_TIMEOUT_S, capture_output=True)
    oracle = np.load(tmp_path / "out.npz")
    tangents, signs = corner_tangents(points, faces, np.arange(len(uv)).reshape(-1, 3), uv, normals)
    assert (signs < 0).any() and (signs > 0).any(), "both orientations are exercised"
    np.testing.assert_array_equal(signs, oracle["signs"])
    angle = np.degrees(np.arccos(np.clip((tangents * oracle["tangents"]).sum(axis=1), -1.0, 1.0)))
    assert angle.max() < ANGLE_TOLERANCE_DEG
