"""Fit an SDF network to a triangle mesh, then wrap it as the frozen bias of an `SDFField`.

Training points per step: fresh area-weighted surface samples (target 0, exact and free)
plus a batch drawn from a pool of uniform-in-box and near-surface points whose signed
distances were computed once (exact unsigned distance, sign from generalized winding
numbers so open meshes work). The pool is computed once because the distance/winding
queries cost far more than an optimizer step on CPU.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import torch
from torch import Tensor

from magicclay.field.sdf import FieldConfig, SDFField, SDFNetwork, SDFOf, field_adam
from magicclay.field.winding import DEFAULT_BETA, cluster_faces, unsigned_distance, winding_number

ADAM_BETAS = (0.9, 0.99)
ADAM_EPS = 1e-15


@dataclass(frozen=True)
class FitConfig:
    """SDF fitting schedule.

    The pool holds `box_fraction` points uniform in the field's box, `bbox_fraction` uniform in
    the mesh's bounding box grown by `bbox_padding` diagonals on each side (where the sign is
    hardest and matters most), and the rest near the surface, split evenly over Gaussian
    offsets whose standard deviations `near_sigmas` are fractions of the bbox diagonal.
    `normal_weight` scales a loss |∇sdf − n|² at `normal_batch` of the surface samples (n the
    face normal; a subset, because the double backward costs about twice the step): value
    targets alone leave the fine grid levels free to tilt the gradient (Spot, 150 steps: median
    cosine to the face normals 0.33 without, 0.997 with), and the editing loop compares SDF
    normals with mesh normals from its first step.
    `eikonal_weight` scales (|∇sdf| − 1)² at `eikonal_batch` of the pool points: value targets
    pin the SDF near the surface only, and between sparse samples the fine levels leave
    gradients of 4–8 (Spot, 200 steps, mean |∇sdf| in the unit ball); the editing loop's
    Eikonal term (weight 1000) would otherwise spend the whole run repairing them.
    The MLP learning rate is 10× the editing loop's 1e-3: fitting starts from scratch, and at
    1e-3 the surface error after a few hundred steps is ~3× larger (measured on Spot).
    """

    field: FieldConfig = field(default_factory=FieldConfig)
    steps: int = 800
    surface_batch: int = 1 << 14
    pool_batch: int = 1 << 14
    pool_size: int = 1 << 17
    box_fraction: float = 0.125
    bbox_fraction: float = 0.25
    bbox_padding: float = 0.1
    near_sigmas: tuple[float, ...] = (0.002, 0.01, 0.05)
    grid_lr: float = 1e-2
    mlp_lr: float = 1e-2
    winding_beta: float = DEFAULT_BETA
    normal_weight: float = 0.03
    normal_batch: int = 1 << 10
    eikonal_weight: float = 0.1
    eikonal_batch: int = 1 << 10


def sample_surface(vertices: Tensor, faces: Tensor, count: int, generator: torch.Generator | None = None) -> Tensor:
    """Area-weighted uniform samples (count, 3) on the triangles (vertices (V,3), faces (F,3))."""
    return sample_surface_with_normals(vertices, faces, count, generator)[0]


def sample_barycentrics(vertices: Tensor, faces: Tensor, count: int,
                        generator: torch.Generator | None = None) -> tuple[Tensor, Tensor, Tensor]:
    """Area-weighted uniform samples on the triangles: face (count,), corner weights (count, 3)
    (of corners 0, 1, 2) and points (count, 3)."""
    triangles = vertices[faces.long()]
    area = torch.linalg.cross(triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0], dim=-1).norm(dim=-1)
    face = torch.multinomial(area, count, replacement=True, generator=generator)
    u, v = torch.rand(2, count, 1, generator=generator, device=vertices.device, dtype=vertices.dtype)
    # sqrt warps the unit square onto the triangle with uniform density (Osada et al.).
    root = u.sqrt()
    weights = torch.cat((1.0 - root, root * (1.0 - v), root * v), dim=1)
    corners = triangles[face]
    points = weights[:, 0:1] * corners[:, 0] + weights[:, 1:2] * corners[:, 1] + weights[:, 2:3] * corners[:, 2]
    return face, weights, points


def sample_surface_with_normals(vertices: Tensor, faces: Tensor, count: int,
                                generator: torch.Generator | None = None) -> tuple[Tensor, Tensor]:
    """Area-weighted surface samples (count, 3) and their unit face normals (count, 3)."""
    face, _, points = sample_barycentrics(vertices, faces, count, generator)
    triangles = vertices[faces.long()[face]]
    normal = torch.linalg.cross(triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0], dim=-1)
    return points, normal / normal.norm(dim=-1, keepdim=True)


def _uniform(low: Tensor, high: Tensor, count: int, generator: torch.Generator | None) -> Tensor:
    return low + (high - low) * torch.rand(count, 3, generator=generator, device=low.device, dtype=low.dtype)


def _pool_points(vertices: Tensor, faces: Tensor, config: FitConfig, generator: torch.Generator | None) -> Tensor:
    grid = config.field.grid
    box_low, box_high = vertices.new_tensor([grid.box_min] * 3), vertices.new_tensor([grid.box_max] * 3)
    low, high = vertices.amin(0), vertices.amax(0)
    diagonal = (high - low).norm()
    padding = config.bbox_padding * diagonal
    box_count = int(config.pool_size * config.box_fraction)
    bbox_count = int(config.pool_size * config.bbox_fraction)
    near_count = (config.pool_size - box_count - bbox_count) // len(config.near_sigmas)
    parts = [_uniform(box_low, box_high, box_count, generator),
             _uniform(low - padding, high + padding, bbox_count, generator)]
    for sigma in config.near_sigmas:
        base = sample_surface(vertices, faces, near_count, generator)
        noise = torch.randn(base.shape, generator=generator, device=base.device, dtype=base.dtype)
        parts.append(base + sigma * diagonal * noise)
    return torch.cat(parts).clamp(grid.box_min, grid.box_max)


def mesh_sdf_samples(vertices: Tensor, faces: Tensor, config: FitConfig = FitConfig(),
                     generator: torch.Generator | None = None, sign_faces: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """Pool of training points (P,3) and their signed distances (P,) (negative inside).
    `sign_faces` (G,3) of the same vertices take part in the distances and the inside test but
    are not sampled (the coarse rest of an asset around a cropped region)."""
    points = _pool_points(vertices, faces, config, generator)
    if sign_faces is not None:
        faces = torch.cat([faces, sign_faces.to(faces)])
    clusters = cluster_faces(vertices, faces)
    inside = winding_number(points, vertices, faces, config.winding_beta, clusters) > 0.5
    distance = unsigned_distance(points, vertices, faces, clusters)
    return points, torch.where(inside, -distance, distance)


def _gradient(network: SDFNetwork, points: Tensor) -> Tensor:
    """∇sdf (N,3) at points (N,3), differentiable w.r.t. the network."""
    return network.evaluate(points.detach(), with_rgb=False)[2]


def _normal_error(network: SDFNetwork, surface: Tensor, normal: Tensor) -> Tensor:
    """Mean |∇sdf − n|² at surface points (N,3) with normals (N,3)."""
    return (_gradient(network, surface) - normal).square().sum(-1).mean()


def _eikonal_error(network: SDFNetwork, points: Tensor) -> Tensor:
    """Mean (|∇sdf| − 1)² at points (N,3)."""
    return (_gradient(network, points).norm(dim=-1) - 1.0).square().mean()


def fit_sdf_network(vertices: Tensor, faces: Tensor, config: FitConfig = FitConfig(),
                    generator: torch.Generator | None = None,
                    progress: Callable[[int, int, float], None] | None = None,
                    sign_faces: Tensor | None = None) -> tuple[SDFNetwork, Tensor]:
    """Fit an `SDFNetwork` to the mesh (vertices (V,3) float32, faces (F,3) int) on their device.

    Returns the network (on that device) and the per-step L2 losses (steps,).
    `progress(step, steps, loss)` is called after every step (1-based). `sign_faces`: see
    `mesh_sdf_samples`.
    """
    vertices = vertices.float()
    points, targets = mesh_sdf_samples(vertices, faces, config, generator, sign_faces)
    network = SDFNetwork(config.field).to(vertices.device)
    optimizer = field_adam(
        [{"params": network.grid_parameters(), "lr": config.grid_lr},
         {"params": network.mlp_parameters(), "lr": config.mlp_lr}],
        ADAM_BETAS, ADAM_EPS)
    losses = torch.empty(config.steps)
    for step in range(config.steps):
        pick = torch.randint(points.shape[0], (config.pool_batch,), generator=generator, device=points.device)
        surface, normal = sample_surface_with_normals(vertices, faces, config.surface_batch, generator)
        batch = torch.cat((points[pick], surface))
        target = torch.cat((targets[pick], targets.new_zeros(config.surface_batch)))
        loss = (network.sdf(batch) - target).square().mean()
        if config.normal_weight > 0:
            loss = loss + config.normal_weight * _normal_error(network, surface[:config.normal_batch],
                                                               normal[:config.normal_batch])
        if config.eikonal_weight > 0:
            loss = loss + config.eikonal_weight * _eikonal_error(network, points[pick[:config.eikonal_batch]])
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        losses[step] = loss.detach()
        if progress is not None:
            progress(step + 1, config.steps, float(losses[step]))
    return network, losses


def fit_sdf(vertices: Tensor, faces: Tensor, config: FitConfig = FitConfig(),
            generator: torch.Generator | None = None,
            progress: Callable[[int, int, float], None] | None = None,
            sign_faces: Tensor | None = None) -> SDFField:
    """SDF field of the mesh: the fitted network as frozen bias + a zero-initialised residual."""
    network, _ = fit_sdf_network(vertices, faces, config, generator, progress, sign_faces)
    return SDFField(config.field, bias=SDFOf(network).eval()).to(vertices.device)
