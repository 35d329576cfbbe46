"""One iteration's renders: the mesh at high resolution, the SDF by volume rendering at low
resolution, and the SDF again at high resolution with samples only around the mesh hits."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from magicclay.field.sdf import SDFField
from magicclay.hybrid.config import RenderConfig
from magicclay.render.camera import Cameras
from magicclay.render.mesh_renderer import MeshTexture, render_mesh
from magicclay.render.volume import DEFAULT_PRUNE_WEIGHT, MeshGuidedConfig, render_mesh_guided, render_volume


@dataclass
class RenderSet:
    mesh: dict[str, torch.Tensor]  # (B, R, R, C) at render.mesh_resolution
    sdf_low: dict[str, torch.Tensor]  # (B, r, r, C) at render.sdf_resolution
    sdf_high: dict[str, torch.Tensor]  # (B, R, R, C), mesh-guided
    sdf_low_directions: torch.Tensor  # (B, r, r, 3) unit ray directions of the low-res render
    hit_points: torch.Tensor  # (N, 3) detached mesh hit points (for Eikonal samples)


def render_all(vertices: torch.Tensor, faces: torch.Tensor, field: SDFField, cameras: Cameras, config: RenderConfig,
               texture: MeshTexture | None = None) -> RenderSet:
    """`texture` colours its faces in the mesh render (the field colours the rest)."""
    mesh = render_mesh(vertices, faces, cameras, config.mesh_resolution, color_fn=field.rgb, texture=texture)
    covered = mesh["face_id"] >= 0
    sdf_low = render_volume(
        field, cameras, config.sdf_resolution, samples_per_ray=config.volume_samples,
        bound_radius=config.volume_bound_radius, prune_weight=DEFAULT_PRUNE_WEIGHT if config.volume_prune else None,
    )
    guided = MeshGuidedConfig(intervals=config.guided_intervals, spread=config.guided_spread)
    sdf_high = render_mesh_guided(field, cameras, mesh["depth"].detach(), covered, guided)
    _, directions = cameras.rays(config.sdf_resolution, config.sdf_resolution)
    return RenderSet(
        mesh=mesh,
        sdf_low=sdf_low,
        sdf_high=sdf_high,
        sdf_low_directions=directions,
        hit_points=mesh["hit_points"].detach()[covered],
    )


def mesh_target_fn(vertices: torch.Tensor, faces: torch.Tensor):
    """A reference guidance `target_fn` rendering a target mesh (optimisation frame) like the SDF renders."""

    def target_fn(cameras: Cameras, resolution: int) -> dict[str, torch.Tensor]:
        return render_mesh(vertices.to(cameras.eye.device), faces.to(cameras.eye.device), cameras, resolution)

    return target_fn
