"""Test meshes, analytic SDFs and an independent manifold checker for tests/mesh."""

from __future__ import annotations

import math

import numpy as np
import torch
import trimesh

from magicclay.mesh import SurfaceMesh

CONE_APEX_HEIGHT = 2.0
CONE_HALF_ANGLE = math.radians(20.0)


def icosphere(subdivisions: int, radius: float = 1.0, dtype=torch.float32) -> SurfaceMesh:
    mesh = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return from_trimesh(mesh, dtype)


def from_trimesh(mesh: trimesh.Trimesh, dtype=torch.float32) -> SurfaceMesh:
    vertices = torch.tensor(np.asarray(mesh.vertices), dtype=dtype)
    faces = torch.tensor(np.asarray(mesh.faces), dtype=torch.int64)
    num_vertices = vertices.shape[0]
    return SurfaceMesh(
        vertices=vertices,
        faces=faces,
        frozen=torch.zeros(num_vertices, dtype=torch.bool),
        vertex_attrs={"source_index": torch.arange(num_vertices)},
        face_attrs={"face_id": torch.arange(faces.shape[0])},
    )


def grid_mesh(n: int, size: float = 1.0, dtype=torch.float32) -> SurfaceMesh:
    """Open n x n quad grid in the z = 0 plane, two triangles per quad, normals +z."""
    xs = torch.linspace(0.0, size, n + 1, dtype=dtype)
    x, y = torch.meshgrid(xs, xs, indexing="ij")
    vertices = torch.stack((x.reshape(-1), y.reshape(-1), torch.zeros_like(x.reshape(-1))), dim=1)
    i, j = torch.meshgrid(torch.arange(n), torch.arange(n), indexing="ij")
    v00 = (i * (n + 1) + j).reshape(-1)
    v10, v01, v11 = v00 + (n + 1), v00 + 1, v00 + n + 2
    faces = torch.cat((torch.stack((v00, v10, v11), 1), torch.stack((v00, v11, v01), 1)))
    return SurfaceMesh(vertices, faces, torch.zeros(vertices.shape[0], dtype=torch.bool),
                       {"source_index": torch.arange(vertices.shape[0])}, {"face_id": torch.arange(faces.shape[0])})


def with_grad(value_fn):
    """sdf_fn from a differentiable value function: gradients by autograd."""

    def sdf_fn(points):
        with torch.enable_grad():
            p = points.detach().requires_grad_(True)
            value = value_fn(p)
            (grad,) = torch.autograd.grad(value.sum(), p)
        return value.detach(), grad

    return sdf_fn


def sphere_value(center=(0.0, 0.0, 0.0), radius=1.0):
    def value(p):
        return (p - torch.tensor(center, dtype=p.dtype)).norm(dim=-1) - radius

    return value


def plane_value(normal=(0.0, 0.0, 1.0), offset=0.0):
    def value(p):
        n = torch.tensor(normal, dtype=p.dtype)
        return p @ (n / n.norm()) - offset

    return value


def capped_cone_value(p):
    """Solid cone with apex (0, 0, 2) opening downward, cut by z >= 0 (exact inside the cap)."""
    q = p - torch.tensor([0.0, 0.0, CONE_APEX_HEIGHT], dtype=p.dtype)
    along = -q[:, 2]
    radial = q[:, :2].norm(dim=-1)
    lateral = radial * math.cos(CONE_HALF_ANGLE) - along * math.sin(CONE_HALF_ANGLE)
    behind_apex = along * math.cos(CONE_HALF_ANGLE) + radial * math.sin(CONE_HALF_ANGLE) < 0
    cone = torch.where(behind_apex, q.norm(dim=-1), lateral)
    return torch.maximum(cone, -p[:, 2])


def horn_value(p):
    """Unit sphere union the capped cone: a horn sticking out of the top."""
    return torch.minimum(sphere_value()(p), capped_cone_value(p))


def check_manifold(mesh: SurfaceMesh) -> None:
    """Assert an oriented manifold: every directed edge once, every undirected edge in 1 or 2
    faces (2 with opposite directions), no degenerate or duplicate faces, no unused vertices,
    vertex fans connected (manifold vertices), tables sized right. Independent of the library."""
    faces = mesh.faces.cpu().numpy()
    num_vertices = mesh.num_vertices
    assert faces.min() >= 0 and faces.max() < num_vertices
    assert (faces[:, 0] != faces[:, 1]).all() and (faces[:, 1] != faces[:, 2]).all() and (faces[:, 2] != faces[:, 0]).all()
    assert len({tuple(sorted(f)) for f in faces.tolist()}) == len(faces), "duplicate faces"
    directed = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    assert len({tuple(e) for e in directed.tolist()}) == len(directed), "inconsistent orientation or non-manifold edge"
    undirected = np.sort(directed, axis=1)
    _, counts = np.unique(undirected, axis=0, return_counts=True)
    assert counts.max() <= 2
    assert len(np.unique(faces)) == num_vertices, "unused vertex"
    # A vertex is manifold when its incident faces form one fan: its link has at most two
    # vertices of degree 1 (boundary) and is connected.
    link_edges: dict[int, list[tuple[int, int]]] = {}
    for a, b, c in faces.tolist():
        link_edges.setdefault(a, []).append((b, c))
        link_edges.setdefault(b, []).append((c, a))
        link_edges.setdefault(c, []).append((a, b))
    for v, edges in link_edges.items():
        successor = {}
        for x, y in edges:
            assert x not in successor, f"vertex {v} is non-manifold"
            successor[x] = y
        starts = set(successor) - set(successor.values())
        assert len(starts) <= 1, f"vertex {v} has several fans"
        node = next(iter(starts)) if starts else edges[0][0]
        seen = {node}
        while node in successor and successor[node] not in seen:
            node = successor[node]
            seen.add(node)
        assert len(seen) == len(set(successor) | set(successor.values())), f"vertex {v} has several fans"
    mesh.check_tables()


def euler_characteristic(mesh: SurfaceMesh) -> int:
    faces = mesh.faces
    edges = torch.unique(torch.sort(torch.cat((faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]])), dim=1).values, dim=0)
    return mesh.num_vertices - edges.shape[0] + mesh.num_faces
