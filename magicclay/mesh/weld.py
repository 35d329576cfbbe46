"""Welding split vertices and counting edge topology, for meshes read from USD."""

from __future__ import annotations

import torch


def weld(points: torch.Tensor, faces: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Merge points with bit-identical coordinates.

    points: (N, 3) float, faces: (F, 3) int64 indices into points.
    Returns (welded_points (W, 3), welded_faces (F, 3), point_to_welded (N,) int64) where
    welded_points[point_to_welded[i]] == points[i] exactly and welded ids follow the order
    of each group's first point, so an already-welded mesh maps to itself.
    """
    unique_rows, inverse = torch.unique(points, dim=0, return_inverse=True)
    num_groups = unique_rows.shape[0]
    order = torch.arange(points.shape[0], device=points.device)
    first_point = torch.full((num_groups,), points.shape[0], dtype=torch.long, device=points.device)
    first_point = first_point.scatter_reduce(0, inverse, order, reduce="amin")
    rank = torch.empty_like(first_point)
    rank[torch.argsort(first_point)] = torch.arange(num_groups, device=points.device)
    point_to_welded = rank[inverse]
    welded_points = points[torch.sort(first_point).values]
    return welded_points, point_to_welded[faces], point_to_welded


def edge_statistics(faces: torch.Tensor) -> dict[str, int]:
    """Counts of undirected edges by how many faces use them.

    faces: (F, 3) int64. Returns {"edges", "boundary_edges" (used once), "non_manifold_edges" (used 3+ times)}.
    """
    edges = torch.cat([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]).sort(dim=1).values
    _, counts = torch.unique(edges, dim=0, return_counts=True)
    return {
        "edges": int(counts.numel()),
        "boundary_edges": int((counts == 1).sum()),
        "non_manifold_edges": int((counts > 2).sum()),
    }
