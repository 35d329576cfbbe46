"""Shape metrics used by tests, experiments and reports."""

from __future__ import annotations

import torch

# Rows of the distance matrix computed at once: 4096 x 20k float64 distances are 650 MB.
CHAMFER_CHUNK = 4096


def _nearest(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Distance (N,) from each point of a (N,3) to its nearest point of b (M,3), float64."""
    b = b.double()
    return torch.cat([torch.cdist(part.double(), b).min(dim=1).values for part in a.split(CHAMFER_CHUNK)])


def chamfer_distance(a: torch.Tensor, b: torch.Tensor) -> float:
    """Two-sided Chamfer distance: the mean of both mean nearest-neighbour distances between
    point sets a (N,3) and b (M,3), in their units (not squared)."""
    return float(0.5 * (_nearest(a, b).mean() + _nearest(b, a).mean()))


def mean_curvature(vertices: torch.Tensor, faces: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(H (V,), area (V,)) float64: the discrete mean curvature at each vertex (cotangent
    Laplacian over the barycentric area; 1/r on a sphere of radius r with outward faces, 0 on
    a plane, negative in a hollow) and that vertex area."""
    from magicclay.mesh.geometry import face_area_normals, vertex_normals

    v, f = vertices.double(), faces.long()
    laplacian = torch.zeros_like(v)
    doubled_areas = face_area_normals(v, f).norm(dim=-1)
    for corner in range(3):
        i, j, k = f[:, corner], f[:, (corner + 1) % 3], f[:, (corner + 2) % 3]
        a, b = v[j] - v[i], v[k] - v[i]
        cotangent = (a * b).sum(-1) / doubled_areas.clamp(min=1e-300)  # the angle at i faces edge (j, k)
        edge = v[k] - v[j]
        laplacian.index_add_(0, j, (cotangent / 2)[:, None] * edge)
        laplacian.index_add_(0, k, -(cotangent / 2)[:, None] * edge)
    area = torch.zeros(len(v), dtype=v.dtype, device=v.device).index_add_(0, f.reshape(-1), (doubled_areas / 6).repeat_interleave(3))
    curvature = -(laplacian * vertex_normals(v, f)).sum(-1) / (2 * area.clamp(min=1e-300))
    return curvature, area


def region_curvature(curvature: torch.Tensor, area: torch.Tensor, region: torch.Tensor) -> tuple[float, float]:
    """(area-weighted mean of H, area-weighted RMS deviation of H from that mean) over the
    vertices flagged in `region` (V,) bool, from `mean_curvature`'s (H, area): how curved a
    region is, and how rough."""
    h, w = curvature[region], area[region] / area[region].sum()
    mean = float((w * h).sum())
    return mean, float((w * (h - mean).square()).sum().sqrt())


def surface_agreement(vertices: torch.Tensor, faces: torch.Tensor, target_vertices: torch.Tensor, target_faces: torch.Tensor,
                      region: torch.Tensor | None = None, target_region: torch.Tensor | None = None) -> dict[str, float]:
    """How closely a surface's region follows a target's, both given as triangles with (F,) bool
    regions (all faces by default): each region face's centroid against the closest point of the
    other whole surface (exact, whatever the two triangulations), weighted by face area, in the
    surfaces' units.

    chamfer_to_target: from the region to the target; chamfer_from_target: from the target's
    region to the surface (a target feature the surface misses shows only here); chamfer: their
    mean; normal_angle_deg: the mean angle between each region face's normal and the normal of
    the target face closest to its centroid, weighted by area."""
    ours, theirs = _faces(vertices, faces), _faces(target_vertices, target_faces)
    region = torch.ones(len(faces), dtype=torch.bool, device=faces.device) if region is None else region
    target_region = torch.ones(len(target_faces), dtype=torch.bool, device=target_faces.device) if target_region is None else target_region
    to_target, closest = _closest(ours[0][region], target_vertices, target_faces)
    from_target, _ = _closest(theirs[0][target_region], vertices, faces)
    cosine = (ours[1][region] * theirs[1][closest]).sum(-1).clamp(-1.0, 1.0)
    area, target_area = ours[2][region], theirs[2][target_region]
    forward = float((area * to_target).sum() / area.sum())
    backward = float((target_area * from_target).sum() / target_area.sum())
    return {"chamfer_to_target": forward, "chamfer_from_target": backward, "chamfer": 0.5 * (forward + backward),
            "normal_angle_deg": float((area * torch.rad2deg(torch.arccos(cosine))).sum() / area.sum())}


def _closest(points: torch.Tensor, vertices: torch.Tensor, faces: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(distance (N,) float64, triangle (N,)) of each point (N, 3) to its closest point on the
    triangles `faces` of `vertices`."""
    from scipy.spatial import cKDTree

    from magicclay.mesh.geometry import closest_triangles

    corners = vertices.detach().double().cpu()[faces.long().cpu()]
    triangle, distance = closest_triangles(cKDTree(corners.mean(dim=1).numpy()), corners, points.detach().double().cpu())
    return distance.to(points.device), triangle.to(faces.device)


def _faces(vertices: torch.Tensor, faces: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(centroids (F, 3), unit normals (F, 3), areas (F,)) float64."""
    corners = vertices.double()[faces.long()]
    normal = torch.linalg.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0], dim=-1)
    length = normal.norm(dim=-1)
    return corners.mean(dim=1), normal / length.clamp(min=torch.finfo(torch.float64).tiny)[:, None], 0.5 * length
