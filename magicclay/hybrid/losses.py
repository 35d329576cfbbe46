"""The loss terms of the hybrid loop, each a small function of tensors.

Images are (B, H, W, C). `x_from_y` terms pull x toward a detached y, so each direction of a
consistency pair is weighted on its own (docs/hyperparameters.md).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

# Keeps log() finite for opacities of exactly 0 or 1.
BCE_EPS = 1e-4


def pull(moving: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean squared error of `moving` against a detached `target`."""
    return F.mse_loss(moving, target.detach())


def downsample(images: torch.Tensor, size: int) -> torch.Tensor:
    """(B, H, W, C) -> (B, size, size, C) by area averaging (mesh renders for low-res terms)."""
    if images.shape[1] == size and images.shape[2] == size:
        return images
    return F.interpolate(images.permute(0, 3, 1, 2), size=(size, size), mode="area").permute(0, 2, 3, 1)


def eikonal(gradients: torch.Tensor) -> torch.Tensor:
    """mean (|∇s| − 1)² over (N, 3) SDF gradients."""
    return (gradients.norm(dim=-1) - 1.0).square().mean()


def freeze(sdf_values: torch.Tensor, weights: torch.Tensor | None = None) -> torch.Tensor:
    """Weighted mean s² at points sampled on the input surface (kept faces, seam band): the
    SDF must keep passing through them."""
    if weights is None:
        return sdf_values.square().mean()
    return (weights * sdf_values.square()).sum() / weights.sum().clamp(min=torch.finfo(weights.dtype).tiny)


def laplacian(vertices: torch.Tensor, edges: torch.Tensor, editable: torch.Tensor) -> torch.Tensor:
    """mean |x − mean(neighbours' x)|² over editable vertices (uniform Laplacian) of per-vertex
    values `vertices` (V, 3). The editing loop passes each vertex's displacement from its rest
    position, so the term smooths what the edit changes and leaves the input's own shape alone:
    on a coarse input the shape's own Laplacian is far from zero, and the term shrank it."""
    num = vertices.shape[0]
    both = torch.cat([edges, edges.flip(1)])
    sums = torch.zeros_like(vertices).index_add(0, both[:, 0], vertices[both[:, 1]])
    degree = torch.zeros(num, dtype=vertices.dtype, device=vertices.device).index_add(
        0, both[:, 0], torch.ones(len(both), dtype=vertices.dtype, device=vertices.device)
    )
    delta = vertices - sums / degree.clamp(min=1.0)[:, None]
    if not editable.any():
        return vertices.new_zeros(())
    return delta[editable].square().sum(dim=-1).mean()


def opacity_bce(opacity: torch.Tensor) -> torch.Tensor:
    """Binary entropy of opacities: pushes the SDF render toward a crisp silhouette."""
    o = opacity.clamp(BCE_EPS, 1.0 - BCE_EPS)
    return -(o * o.log() + (1.0 - o) * (1.0 - o).log()).mean()


def normal_orientation(normals: torch.Tensor, opacity: torch.Tensor, directions: torch.Tensor) -> torch.Tensor:
    """Penalty on visible normals facing away from the camera: mean o · max(0, n·d)²."""
    facing_away = (normals * directions).sum(dim=-1, keepdim=True).clamp(min=0.0)
    return (opacity.detach() * facing_away.square()).mean()
