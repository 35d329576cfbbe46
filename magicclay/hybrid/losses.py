"""The loss terms of the hybrid loop, each a small function of tensors.

Images are (B, H, W, C). `x_from_y` terms pull x toward a detached y, so each direction of a
consistency pair is weighted on its own (docs/hyperparameters.md).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from magicclay.mesh.adjacency import uniform_laplacian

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


def laplacian(vertices: torch.Tensor, edges: torch.Tensor, editable: torch.Tensor,
              target: torch.Tensor | None = None) -> torch.Tensor:
    """mean |δ − target|² over editable vertices, δ the uniform Laplacian
    (`magicclay.mesh.adjacency.uniform_laplacian`) and `target` (V, 3) the input's own δ (zero
    by default: the authors' term). With the input's δ as the target, an edit that changes
    nothing feels no pull: a coarse input's own δ is far from zero, and the authors' term
    shrank it."""
    if not editable.any():
        return vertices.new_zeros(())
    delta = uniform_laplacian(vertices, edges)
    if target is not None:
        delta = delta - target
    return delta[editable].square().sum(dim=-1).mean()


def opacity_bce(opacity: torch.Tensor) -> torch.Tensor:
    """Binary entropy of opacities: pushes the SDF render toward a crisp silhouette."""
    o = opacity.clamp(BCE_EPS, 1.0 - BCE_EPS)
    return -(o * o.log() + (1.0 - o) * (1.0 - o).log()).mean()


def normal_orientation(normals: torch.Tensor, opacity: torch.Tensor, directions: torch.Tensor) -> torch.Tensor:
    """Penalty on visible normals facing away from the camera: mean o · max(0, n·d)²."""
    facing_away = (normals * directions).sum(dim=-1, keepdim=True).clamp(min=0.0)
    return (opacity.detach() * facing_away.square()).mean()
