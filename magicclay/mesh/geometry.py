"""Per-face and per-vertex geometric quantities of triangle meshes (vectorised, any device)."""

from __future__ import annotations

import torch

# Keeps normalisation finite on degenerate triangles without biasing healthy ones.
NORMAL_EPS = 1e-12
# circumradius / (2 * inradius) = a b c (a + b + c) / (16 A^2); 16 comes from Heron's formula.
SLIVER_DENOMINATOR = 16.0
# Candidate triangles per point of `closest_triangles`: the nearest centroids hold the closest
# triangle unless neighbouring triangles differ in size by far more than a mesh's do (Spot's,
# CesiumMan's).
CLOSEST_CANDIDATES = 8


def triangle_corners(vertices: torch.Tensor, faces: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Three (F, 3) float tensors: the corner positions of every face."""
    # One gather, not three: its backward is one scatter-add, whose summation order the
    # renderer's gradients (and so every optimised edit) were measured with.
    return vertices[faces].unbind(dim=1)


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


def closest_points_on_triangles(points: torch.Tensor, corners: torch.Tensor) -> torch.Tensor:
    """(N, 3) float barycentrics (of corners 0, 1, 2) of the point of each triangle closest to
    each point: points (N, 3), corners (N, 3, 3). Degenerate triangles fall back to their
    closest edge point."""
    a, b, c = corners.unbind(dim=1)
    ab, ac = b - a, c - a
    # Project onto the plane in the (ab, ac) basis, then clamp into the triangle: inside points
    # keep their projection, outside ones go to the closest of the three edges.
    gram = torch.stack((torch.stack(((ab * ab).sum(-1), (ab * ac).sum(-1)), -1),
                        torch.stack(((ab * ac).sum(-1), (ac * ac).sum(-1)), -1)), -2)
    rhs = torch.stack((((points - a) * ab).sum(-1), ((points - a) * ac).sum(-1)), -1)
    det = gram[:, 0, 0] * gram[:, 1, 1] - gram[:, 0, 1] ** 2
    ok = det > torch.finfo(points.dtype).eps * (gram[:, 0, 0] * gram[:, 1, 1]).clamp(min=torch.finfo(points.dtype).tiny)
    safe = torch.where(ok, det, torch.ones_like(det))
    v = (gram[:, 1, 1] * rhs[:, 0] - gram[:, 0, 1] * rhs[:, 1]) / safe
    w = (gram[:, 0, 0] * rhs[:, 1] - gram[:, 0, 1] * rhs[:, 0]) / safe
    inside = ok & (v >= 0) & (w >= 0) & (v + w <= 1)
    best = torch.stack((1 - v - w, v, w), dim=-1)
    best_distance = torch.where(inside, torch.zeros_like(v), torch.full_like(v, float("inf")))
    for start, end in ((0, 1), (1, 2), (2, 0)):
        p, q = corners[:, start], corners[:, end]
        t = (((points - p) * (q - p)).sum(-1) / (q - p).square().sum(-1).clamp(min=torch.finfo(points.dtype).tiny)).clamp(0, 1)
        distance = (p + t[:, None] * (q - p) - points).norm(dim=-1)
        closer = ~inside & (distance < best_distance)
        weights = torch.zeros_like(best)
        weights[:, start], weights[:, end] = 1 - t, t
        best = torch.where(closer[:, None], weights, best)
        best_distance = torch.where(closer, distance, best_distance)
    return best


def closest_triangles(centroid_tree, corners: torch.Tensor, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(N,) int64 id of the triangle of `corners` (T, 3, 3) float64 closest to each of `points`
    (N, 3) float64, among its CLOSEST_CANDIDATES nearest by centroid (`centroid_tree`: a scipy
    cKDTree of the corners' centroids, built once by the caller), and (N,) the distance to it."""
    candidates = min(CLOSEST_CANDIDATES, len(corners))
    _, ids = centroid_tree.query(points.numpy(), k=candidates)
    ids = torch.from_numpy(ids.reshape(len(points), candidates))
    near = corners[ids.reshape(-1)]
    repeated = points.repeat_interleave(candidates, dim=0)
    bary = closest_points_on_triangles(repeated, near)
    distance = ((bary[:, :, None] * near).sum(dim=1) - repeated).norm(dim=-1).reshape(len(points), candidates)
    best = distance.argmin(dim=1)
    rows = torch.arange(len(points))
    return ids[rows, best], distance[rows, best]
