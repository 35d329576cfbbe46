"""Per-face and per-vertex geometric quantities of triangle meshes (vectorised, any device)."""

from __future__ import annotations

import torch

# Keeps normalisation finite on degenerate triangles without biasing healthy ones.
NORMAL_EPS = 1e-12
# circumradius / (2 * inradius) = a b c (a + b + c) / (16 A^2); 16 comes from Heron's formula.
SLIVER_DENOMINATOR = 16.0


def triangle_corners(vertices: torch.Tensor, faces: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Three (F, 3) float tensors: the corner positions of every face."""
    return vertices[faces[:, 0]], vertices[faces[:, 1]], vertices[faces[:, 2]]


def face_area_normals(vertices: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """(F, 3) float: cross product of the two edges at corner 0 (length = twice the area)."""
    p0, p1, p2 = triangle_corners(vertices, faces)
    return torch.linalg.cross(p1 - p0, p2 - p0)


def face_normals(vertices: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """(F, 3) float unit normals (counter-clockwise = outward); zero on degenerate faces."""
    return normalize(face_area_normals(vertices, faces))


def face_areas(vertices: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """(F,) float triangle areas."""
    return 0.5 * face_area_normals(vertices, faces).norm(dim=-1)


def vertex_normals(vertices: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """(V, 3) float unit area-weighted vertex normals; zero on isolated vertices."""
    weighted = face_area_normals(vertices, faces)
    summed = torch.zeros_like(vertices).index_add(0, faces.reshape(-1), weighted.repeat_interleave(3, dim=0))
    return normalize(summed)


def normalize(vectors: torch.Tensor) -> torch.Tensor:
    """(..., 3) float unit vectors; zero vectors stay zero."""
    return vectors / vectors.norm(dim=-1, keepdim=True).clamp(min=NORMAL_EPS)


def sliver_ratio(p0: torch.Tensor, p1: torch.Tensor, p2: torch.Tensor) -> torch.Tensor:
    """(...,) float circumradius / (2 * inradius) of triangles given by (..., 3) corners.

    1 for an equilateral triangle, growing without bound as it degenerates (inf at zero area).
    """
    a = (p1 - p2).norm(dim=-1)
    b = (p2 - p0).norm(dim=-1)
    c = (p0 - p1).norm(dim=-1)
    double_area = torch.linalg.cross(p1 - p0, p2 - p0).norm(dim=-1)
    area_sq = 0.25 * double_area.square()
    ratio = a * b * c * (a + b + c) / (SLIVER_DENOMINATOR * area_sq)
    return torch.where(area_sq > 0, ratio, torch.full_like(ratio, float("inf")))


def vertex_edge_length(vertices: torch.Tensor, edges: torch.Tensor) -> torch.Tensor:
    """(V,) float mean length of the edges at each vertex; 0 on isolated vertices."""
    lengths = (vertices[edges[:, 0]] - vertices[edges[:, 1]]).norm(dim=-1)
    ends = edges.reshape(-1)
    total = torch.zeros(vertices.shape[0], dtype=vertices.dtype, device=vertices.device)
    total = total.index_add(0, ends, lengths.repeat_interleave(2))
    count = torch.bincount(ends, minlength=vertices.shape[0]).to(vertices.dtype)
    return total / count.clamp(min=1)
