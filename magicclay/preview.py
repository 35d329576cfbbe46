"""Pictures of a run: before/after turntables, a loss plot, a remeshing density view."""

from __future__ import annotations

import io
import math
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from magicclay.hybrid.events import LossHistory
from magicclay.hybrid.loop import KeptTexture
from magicclay.hybrid.normalize import Normalization
from magicclay.mesh import SurfaceMesh
from magicclay.mesh.geometry import face_areas
from magicclay.render.camera import cameras_along, cone_directions, orbit_cameras
from magicclay.render.mesh_renderer import render_mesh

TURNTABLE_VIEWS = 6
TURNTABLE_RESOLUTION = 256
TURNTABLE_ELEVATION_DEG = 20.0
TURNTABLE_DISTANCE = 1.8
TURNTABLE_FOV_DEG = 45.0
REGION_VIEW_TILT_DEG = 35.0
BACKGROUND = 1.0
LIGHT = (0.3, 0.8, 0.5)
AMBIENT = 0.25
# Faces in the selected region are tinted so the edit stands out in the strip.
EDIT_TINT = np.array([1.0, 0.55, 0.25])


def turntable(mesh: SurfaceMesh, frame: Normalization, up_axis: str, views: int = TURNTABLE_VIEWS,
              resolution: int = TURNTABLE_RESOLUTION, face_colors: torch.Tensor | None = None,
              color_fn: Callable[[torch.Tensor], torch.Tensor] | None = None,
              texture: KeptTexture | None = None, axis: torch.Tensor | None = None) -> np.ndarray:
    """(resolution, views·resolution, 3) float image in [0, 1]: Lambert-shaded views around the mesh,
    or, with an `axis` (3,) in the frame (a region edit's mean normal), around that axis
    REGION_VIEW_TILT_DEG off it, so every view sees the edited side.

    Base colour: white, or `face_colors` (F, 3), or the edit's look: `color_fn` (local points ->
    linear RGB, the appearance field) with `texture` on the kept faces."""
    vertices = frame.to_frame(mesh.vertices.detach().float())
    azimuth = torch.arange(views, dtype=torch.float32) * (2 * math.pi / views)
    if axis is None:
        cameras = orbit_cameras(
            elevation=torch.full((views,), math.radians(TURNTABLE_ELEVATION_DEG)),
            azimuth=azimuth,
            distance=TURNTABLE_DISTANCE,
            fov_y=math.radians(TURNTABLE_FOV_DEG),
            up_axis=up_axis,
            device=vertices.device,
        )
    else:
        directions = cone_directions(axis.float().cpu(), torch.full((views,), math.radians(REGION_VIEW_TILT_DEG)), azimuth)
        cameras = cameras_along(directions, TURNTABLE_DISTANCE, math.radians(TURNTABLE_FOV_DEG), up_axis=up_axis)
    field = (lambda points: color_fn(frame.to_local(points))) if color_fn is not None else None
    with torch.no_grad():
        out = render_mesh(vertices, mesh.faces, cameras, resolution, color_fn=field,
                          texture=texture.on(mesh) if texture is not None else None)
    light = torch.tensor(LIGHT) / torch.tensor(LIGHT).norm()
    camera_light = _camera_space_light(cameras, light)
    shade = AMBIENT + (1 - AMBIENT) * (out["normal"] * camera_light[:, None, None, :]).sum(-1).abs()
    base = torch.ones_like(out["normal"])
    if color_fn is not None or texture is not None:
        base = torch.where((out["face_id"] >= 0)[..., None], out["rgb"], base)
    elif face_colors is not None:
        ids = out["face_id"].clamp(min=0)
        base = torch.where((out["face_id"] >= 0)[..., None], face_colors[ids], base)
    opacity = out["opacity"].clamp(0, 1)
    image = base * shade[..., None] * opacity + BACKGROUND * (1 - opacity)
    return image.permute(1, 0, 2, 3).reshape(resolution, views * resolution, 3).clamp(0, 1).numpy()


def _camera_space_light(cameras, light: torch.Tensor) -> torch.Tensor:
    """A headlight-ish direction that turns with each camera, so every view is lit alike."""
    rotation = cameras.world_to_cam[:, :3, :3]
    return torch.einsum("bji,j->bi", rotation, light)


def region_colors(mesh: SurfaceMesh) -> torch.Tensor:
    """(F, 3) tint of faces with an editable vertex."""
    editable = (~mesh.frozen[mesh.faces]).any(dim=1)
    colors = torch.ones(mesh.num_faces, 3)
    colors[editable] = torch.from_numpy(EDIT_TINT).float()
    return colors


def density_colors(mesh: SurfaceMesh) -> torch.Tensor:
    """(F, 3) faces coloured by log face area: small (dense) faces dark blue, large ones yellow."""
    import matplotlib

    log_area = face_areas(mesh.vertices.detach().float(), mesh.faces).clamp(min=1e-20).log()
    span = (log_area - log_area.min()) / (log_area.max() - log_area.min()).clamp(min=1e-12)
    return torch.from_numpy(matplotlib.colormaps["viridis"](span.numpy())[:, :3]).float()


def write_png(path: Path, image: np.ndarray) -> None:
    """8-bit sRGB PNG of a linear (H, W, 3) image with row 0 at the top, atomically."""
    from magicclay.usd.images import write_texture

    path.parent.mkdir(parents=True, exist_ok=True)
    write_texture(path, np.ascontiguousarray(np.clip(image, 0, 1)[::-1], dtype=np.float32), "png")


def loss_plot(history: LossHistory, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    from magicclay.atomic import write_bytes

    figure, (losses_axis, faces_axis) = plt.subplots(2, 1, figsize=(8, 6), sharex=True, height_ratios=(3, 1))
    for name, values in history.terms.items():
        values = np.asarray(values, dtype=float)
        if np.isfinite(values).any() and np.nanmax(np.abs(values)) > 0:
            losses_axis.plot(history.iterations, np.abs(values), label=name, linewidth=1)
    losses_axis.set_yscale("log")
    losses_axis.set_ylabel("loss (unweighted)")
    losses_axis.legend(fontsize=7, ncol=3)
    faces_axis.plot(history.iterations, history.faces, color="black", linewidth=1)
    faces_axis.set_ylabel("faces")
    faces_axis.set_xlabel("iteration")
    figure.tight_layout()
    encoded = io.BytesIO()
    figure.savefig(encoded, dpi=100, format="png")
    plt.close(figure)
    write_bytes(path, encoded.getvalue())


def write_previews(folder: Path, before: SurfaceMesh, after: SurfaceMesh, history: LossHistory, up_axis: str,
                   appearance: Callable[[torch.Tensor], torch.Tensor] | None = None, texture=None,
                   region: tuple[Normalization, torch.Tensor] | None = None) -> list[Path]:
    """before.png, after.png, density.png, losses.png in `folder`; with the edit's
    `appearance` (and the input's `texture`, e.g. `FrozenTexture`) also after_color.png.
    `region` (a region edit's frame and mean normal) frames the views on the edit."""
    frame, axis = region if region is not None else (Normalization.fit(before.vertices.float()), None)
    views = {"up_axis": up_axis, "axis": axis}
    paths = {
        "before.png": turntable(before, frame, face_colors=region_colors(before), **views),
        "after.png": turntable(after, frame, face_colors=region_colors(after), **views),
        "density.png": turntable(after, frame, face_colors=density_colors(after), **views),
    }
    if appearance is not None:
        kept = KeptTexture.of(texture, after.device)
        paths["after_color.png"] = turntable(after, frame, color_fn=appearance, texture=kept, **views)
    written = []
    for name, image in paths.items():
        write_png(folder / name, image)
        written.append(folder / name)
    loss_plot(history, folder / "losses.png")
    written.append(folder / "losses.png")
    return written
