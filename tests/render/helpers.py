"""Meshes and the Embree oracle shared by the render tests."""

from __future__ import annotations

import numpy as np
import torch
import trimesh
from trimesh.ray.ray_pyembree import RayMeshIntersector

from tests.conftest import shared_data

# Spot is normalised to a bounding sphere of radius 1 (inside the radius-2 box), which
# keeps the default cameras (distance 2 - 2.5) outside the shape.
UNIT_RADIUS = 1.0


def icosphere(subdivisions: int = 3) -> tuple[torch.Tensor, torch.Tensor]:
    mesh = trimesh.creation.icosphere(subdivisions, radius=UNIT_RADIUS)
    return torch.tensor(mesh.vertices, dtype=torch.float32), torch.tensor(mesh.faces, dtype=torch.int64)


def spot() -> tuple[torch.Tensor, torch.Tensor]:
    mesh = trimesh.load(shared_data("spot", "spot_triangulated.obj"), process=False, force="mesh")
    verts = torch.tensor(mesh.vertices, dtype=torch.float32)
    centre = (verts.amax(0) + verts.amin(0)) / 2
    verts = verts - centre
    verts = verts * (UNIT_RADIUS / verts.norm(dim=-1).max())
    return verts, torch.tensor(mesh.faces, dtype=torch.int64)


def embree_hits(vertices: torch.Tensor, faces: torch.Tensor, origins: torch.Tensor, dirs: torch.Tensor):
    """First hits of rays (N, 3): face id (N,) int64 (-1 = miss) and barycentrics (N, 3)."""
    mesh = trimesh.Trimesh(vertices.double().numpy(), faces.numpy(), process=False)
    tri, ray, loc = RayMeshIntersector(mesh).intersects_id(
        origins.double().numpy(), dirs.double().numpy(), multiple_hits=False, return_locations=True)
    ids = np.full(origins.shape[0], -1, dtype=np.int64)
    ids[ray] = tri
    bary = np.zeros((origins.shape[0], 3))
    bary[ray] = trimesh.triangles.points_to_barycentric(mesh.triangles[tri], loc)
    return torch.from_numpy(ids), torch.from_numpy(bary)
