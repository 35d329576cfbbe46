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
