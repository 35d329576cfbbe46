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
