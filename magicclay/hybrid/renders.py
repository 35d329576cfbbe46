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

# The context (magicclay.hybrid.region) is drawn in this flat grey: it has no appearance of its own.
CONTEXT_GREY = 0.5
# Images that take the context behind or in front of them.
# The renders' premultiplied ray distance (B, H, W, 1): the volume renders' composited depth, a
# mesh render's hit distance times its coverage; what reference guidance compares as depth (a
# normal map pins a surface's orientation, not how far it is).
COVERAGE_DEPTH = "coverage_depth"
COMPOSITED = ("rgb", "normal", "opacity", COVERAGE_DEPTH)
# The key of a composited mesh render's (B, H, W) bool image of the pixels that show the context.
CONTEXT_SHOWN = "context_shown"


@dataclass
class RenderSet:
    mesh: dict[str, torch.Tensor]  # (B, R, R, C) at render.mesh_resolution
    sdf_low: dict[str, torch.Tensor]  # (B, r, r, C) at render.sdf_resolution
    sdf_high: dict[str, torch.Tensor]  # (B, R, R, C), mesh-guided
    sdf_low_directions: torch.Tensor  # (B, r, r, 3) unit ray directions of the low-res render
    hit_points: torch.Tensor  # (N, 3) detached mesh hit points (for Eikonal samples)


def render_all(vertices: torch.Tensor, faces: torch.Tensor, field: SDFField, cameras: Cameras, config: RenderConfig,
               texture: MeshTexture | None = None, context=None) -> RenderSet:
    """`texture` colours its faces in the mesh render (the field colours the rest). `context`
    (magicclay.hybrid.region.ContextMesh) is the uneditable rest of a cropped edit: every
    render shows it, without gradients, in front of or behind what it renders, so pixels where
    it occludes the edit are the same in all of them."""
    mesh = with_coverage_depth(render_mesh(vertices, faces, cameras, config.mesh_resolution, color_fn=field.rgb, texture=texture))
    high = low = None
    if context is not None:
        high = render_context(context, cameras, config.mesh_resolution)
        low = render_context(context, cameras, config.sdf_resolution)
        mesh = depth_composite(mesh, high)
    covered = mesh["face_id"] >= 0
    sdf_low = with_coverage_depth(render_volume(
        field, cameras, config.sdf_resolution, samples_per_ray=config.volume_samples,
        bound_radius=config.volume_bound_radius, prune_weight=DEFAULT_PRUNE_WEIGHT if config.volume_prune else None,
        max_depth=None if low is None else _stop_before(low, config.guided_spread),
    ), premultiplied=True)
    guided = MeshGuidedConfig(intervals=config.guided_intervals, spread=config.guided_spread, normalized=config.guided_normalized)
    sdf_high = with_coverage_depth(render_mesh_guided(field, cameras, mesh["depth"].detach(), covered, guided), premultiplied=True)
    if context is not None:
        sdf_low, sdf_high = over(sdf_low, low), over(sdf_high, high)
    _, directions = cameras.rays(config.sdf_resolution, config.sdf_resolution)
    return RenderSet(
        mesh=mesh,
        sdf_low=sdf_low,
        sdf_high=sdf_high,
        sdf_low_directions=directions,
        hit_points=mesh["hit_points"].detach()[covered],
    )


def render_context(context, cameras: Cameras, resolution: int) -> dict[str, torch.Tensor]:
    """The context's render (no gradients), flat grey. Pixels it cannot shade (a face seen
    exactly edge-on gives no barycentrics) are left empty rather than poisoning every render
    it is composited into."""
    with torch.no_grad():
        images = render_mesh(context.vertices, context.faces, cameras, resolution)
        broken = ~torch.isfinite(images["normal"]).all(dim=-1) | ~torch.isfinite(images["depth"])
        for key in ("normal", "opacity", "depth", "hit_points"):
            images[key] = torch.where(broken[..., None] if images[key].dim() == 4 else broken, 0.0, images[key])
        images["face_id"] = torch.where(broken, -1, images["face_id"])
    images["rgb"] = CONTEXT_GREY * images["opacity"].expand(*images["opacity"].shape[:-1], 3)
    return with_coverage_depth(images)


def with_coverage_depth(images: dict[str, torch.Tensor], premultiplied: bool = False) -> dict[str, torch.Tensor]:
    """`images` with COVERAGE_DEPTH: their depth (B, H, W) times their coverage, or as it is when
    already `premultiplied` (volume renders)."""
    depth = images["depth"] if premultiplied else images["depth"] * images["opacity"][..., 0]
    return {**images, COVERAGE_DEPTH: depth[..., None]}


def _stop_before(context: dict[str, torch.Tensor], margin: float) -> torch.Tensor:
    """(B, H, W) ray distances at which volume rays stop: `margin` before the context's surface,
    so the SDF's own copy of that surface does not show through it; unbounded where it is absent."""
    return torch.where(context["face_id"] >= 0, context["depth"] - margin, torch.inf)


def over(front: dict[str, torch.Tensor], back: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """`front` composited over `back` (both premultiplied): image + (1 − front opacity) · back."""
    out = dict(front)
    remaining = 1.0 - front["opacity"]
    for key in COMPOSITED:
        out[key] = front[key] + remaining * back[key].to(front[key])
    return out


def depth_composite(mesh: dict[str, torch.Tensor], context: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """A mesh render combined with the context's render by depth: the context wherever its
    surface is nearer, the mesh over it elsewhere. Occluded mesh pixels lose their face id (no
    SDF samples behind the occluder); `CONTEXT_SHOWN` (B, H, W) bool marks the pixels that show
    the context, which are kept surface as much as the kept faces of the mesh are."""
    mine = mesh["face_id"] >= 0
    theirs = context["face_id"] >= 0
    hidden = theirs & (~mine | (context["depth"] < mesh["depth"]))
    composited = over(mesh, context)
    out = dict(mesh)
    for key in COMPOSITED:
        out[key] = torch.where(hidden[..., None], context[key].to(mesh[key]), composited[key])
    out["face_id"] = torch.where(hidden, -1, mesh["face_id"])
    out[CONTEXT_SHOWN] = hidden
    return out


def kept_pixels(mesh: dict[str, torch.Tensor], kept_faces: torch.Tensor) -> torch.Tensor:
    """(B, H, W) bool: the pixels of a mesh render that show one of the (F,) `kept_faces` or,
    composited, the context (`CONTEXT_SHOWN`): what an edit must not pull."""
    face_id = mesh["face_id"]
    kept = kept_faces[face_id.clamp(min=0)] & (face_id >= 0)
    return kept | mesh[CONTEXT_SHOWN] if CONTEXT_SHOWN in mesh else kept


def mesh_target_fn(vertices: torch.Tensor, faces: torch.Tensor, context=None):
    """A reference guidance `target_fn` rendering a target mesh (optimisation frame) like the SDF
    renders: over and under the `context` of a cropped edit when there is one."""

    def target_fn(cameras: Cameras, resolution: int) -> dict[str, torch.Tensor]:
        device = cameras.eye.device
        images = with_coverage_depth(render_mesh(vertices.to(device), faces.to(device), cameras, resolution))
        if context is None:
            return images
        return depth_composite(images, render_context(context.to(device), cameras, resolution))

    return target_fn
