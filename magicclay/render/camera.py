"""Batches of pinhole cameras on an orbit around the origin, in OpenGL conventions.

Camera space looks down -Z with +Y up; clip space is OpenGL's (x, y, z in [-w, w]).
Angles are radians everywhere except in `CameraRanges`, whose fields say `_deg`.

Orbit parametrisation (Y-up world): azimuth 0 puts the eye on +Z, azimuth grows towards +X,
elevation +90 deg looks straight down. A Z-up world is the same rig rotated so that the
Y-up world's +Y is +Z and its +Z is -Y (azimuth 0 looks from -Y, the usual "front").
The image-right axis is the derivative of the eye with respect to azimuth, so the rig has
no singularity at the poles (elevation +-90 deg is allowed and continuous).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import torch
from torch import Tensor

UP_AXES = ("Y", "Z", "-Y", "-Z")
# The rotations about X that take the Y-up rig's up onto each axis: to Z, (x, y, z) -> (x, -z, y);
# to -Y (a prim turned upside down), half a turn; to -Z, a quarter turn the other way.
_UP_ROTATIONS = {
    "Z": ((1.0, 0.0, 0.0), (0.0, 0.0, -1.0), (0.0, 1.0, 0.0)),
    "-Y": ((1.0, 0.0, 0.0), (0.0, -1.0, 0.0), (0.0, 0.0, -1.0)),
    "-Z": ((1.0, 0.0, 0.0), (0.0, 0.0, 1.0), (0.0, -1.0, 0.0)),
}


@dataclass
class Cameras:
    """A batch of B pinhole cameras.

    world_to_cam: (B, 4, 4) float32, rigid transform into camera space.
    projection:   (B, 4, 4) float32, OpenGL perspective from vertical fov, aspect, near, far.
    eye:          (B, 3) float32 camera centres in world space.
    fov_y, elevation, azimuth, distance: (B,) float32, radians / world units.
    """

    world_to_cam: Tensor
    projection: Tensor
    eye: Tensor
    fov_y: Tensor
    elevation: Tensor
    azimuth: Tensor
    distance: Tensor

    def __len__(self) -> int:
        return int(self.eye.shape[0])

    @property
    def device(self) -> torch.device:
        return self.eye.device

    def mvp(self) -> Tensor:
        """(B, 4, 4) projection @ world_to_cam (world -> clip)."""
        return self.projection @ self.world_to_cam

    def rays(self, height: int, width: int) -> tuple[Tensor, Tensor]:
        """Rays through pixel centres, consistent with `projection` at any resolution.

        Returns origins (B, H, W, 3) and unit directions (B, H, W, 3) in world space,
        row 0 = top of the image (NDC y = +1 side), column 0 = left (NDC x = -1 side).
        """
        device, dtype = self.eye.device, self.eye.dtype
        ndc_x = (torch.arange(width, device=device, dtype=dtype) + 0.5) * (2.0 / width) - 1.0
        ndc_y = 1.0 - (torch.arange(height, device=device, dtype=dtype) + 0.5) * (2.0 / height)
        # projection[0,0] = 1/tan(half fov_x) and [1,1] = 1/tan(half fov_y) for any aspect.
        tan_x = (1.0 / self.projection[:, 0, 0]).view(-1, 1, 1)
        tan_y = (1.0 / self.projection[:, 1, 1]).view(-1, 1, 1)
        x = ndc_x.view(1, 1, width) * tan_x
        y = ndc_y.view(1, height, 1) * tan_y
        x, y = torch.broadcast_tensors(x, y)
        dirs_cam = torch.stack([x, y, -torch.ones_like(x)], dim=-1)
        # Camera -> world rotation is the transpose of world_to_cam's rotation block.
        rotation = self.world_to_cam[:, :3, :3]
        dirs = torch.einsum("bhwj,bjk->bhwk", dirs_cam, rotation)
        dirs = dirs / dirs.norm(dim=-1, keepdim=True)
        origins = self.eye.view(-1, 1, 1, 3).expand_as(dirs)
        return origins, dirs

    def to(self, device) -> "Cameras":
        return Cameras(**{f.name: getattr(self, f.name).to(device) for f in fields(self)})

    def __getitem__(self, index) -> "Cameras":
        """Sub-batch; `index` is anything that indexes dim 0 (int keeps a batch of one)."""
        if isinstance(index, int):
            index = slice(index, index + 1 if index != -1 else None)
        return Cameras(**{f.name: getattr(self, f.name)[index] for f in fields(self)})


@dataclass(frozen=True)
class CameraRanges:
    """Sampling ranges of `sample_cameras` (the authors' rig, docs/hyperparameters.md)."""

    distance: tuple[float, float] = (2.0, 2.5)
    fov_y_deg: tuple[float, float] = (40.0, 70.0)
    elevation_deg: tuple[float, float] = (-10.0, 90.0)
    near: float = 0.1
    far: float = 100.0


def perspective(fov_y: Tensor, aspect: float, near: float, far: float) -> Tensor:
    """(B,) vertical fov in radians -> (B, 4, 4) OpenGL projection (clip z in [-w, w])."""
    focal = 1.0 / torch.tan(fov_y / 2.0)
    proj = torch.zeros(fov_y.shape[0], 4, 4, device=fov_y.device, dtype=fov_y.dtype)
    proj[:, 0, 0] = focal / aspect
    proj[:, 1, 1] = focal
    proj[:, 2, 2] = (far + near) / (near - far)
    proj[:, 2, 3] = 2.0 * far * near / (near - far)
    proj[:, 3, 2] = -1.0
    return proj


def _as_batch(value, batch: int, device, dtype=torch.float32) -> Tensor:
    """A float or a 1- or B-element tensor as a (B,) tensor of its own."""
    tensor = torch.as_tensor(value, dtype=dtype, device=device).reshape(-1)
    if tensor.numel() not in (1, batch):
        raise ValueError(f"camera parameter has {tensor.numel()} values for a batch of {batch}")
    return tensor.expand(batch).clone()


def _orbit_frame(elevation: Tensor, azimuth: Tensor, up_axis: str) -> tuple[Tensor, Tensor, Tensor]:
    """Unit backward (eye direction), right and up vectors, each (B, 3), in world space."""
    ce, se = torch.cos(elevation), torch.sin(elevation)
    ca, sa = torch.cos(azimuth), torch.sin(azimuth)
    zero = torch.zeros_like(ca)
    backward = torch.stack([ce * sa, se, ce * ca], dim=-1)
    right = torch.stack([ca, zero, -sa], dim=-1)
    up = torch.cross(backward, right, dim=-1)
    if up_axis in _UP_ROTATIONS:
        turn = _up_rotation(up_axis, elevation)
        backward, right, up = (vec @ turn.T for vec in (backward, right, up))
    return backward, right, up


def _up_rotation(up_axis: str, like: Tensor) -> Tensor:
    """(3, 3) the rotation of _UP_ROTATIONS that takes the Y-up rig onto `up_axis`, as `like`'s
    device and dtype."""
    return torch.tensor(_UP_ROTATIONS[up_axis], device=like.device, dtype=like.dtype)


def orbit_cameras(
    elevation,
    azimuth,
    distance,
    fov_y,
    near: float = 0.1,
    far: float = 100.0,
    up_axis: str = "Y",
    device="cpu",
    aspect: float = 1.0,
) -> Cameras:
    """Cameras on a sphere looking at the origin.

    elevation, azimuth, fov_y: radians; distance: world units. Each is a float or a (B,)
    tensor; floats broadcast to the batch size of the tensors. `aspect` = width / height.
    """
    if up_axis not in UP_AXES:
        raise ValueError(f"up_axis must be one of {UP_AXES}, got {up_axis!r}")
    sizes = [torch.as_tensor(v).numel() for v in (elevation, azimuth, distance, fov_y)]
    batch = max(sizes)
    elevation, azimuth, distance, fov_y = (
        _as_batch(v, batch, device) for v in (elevation, azimuth, distance, fov_y)
    )
    backward, right, up = _orbit_frame(elevation, azimuth, up_axis)
    eye = backward * distance[:, None]
    rotation = torch.stack([right, up, backward], dim=1)
    world_to_cam = torch.zeros(batch, 4, 4, device=eye.device, dtype=eye.dtype)
    world_to_cam[:, :3, :3] = rotation
    world_to_cam[:, :3, 3] = -(rotation @ eye[:, :, None])[:, :, 0]
    world_to_cam[:, 3, 3] = 1.0
    return Cameras(
        world_to_cam=world_to_cam,
        projection=perspective(fov_y, aspect, near, far),
        eye=eye,
        fov_y=fov_y,
        elevation=elevation,
        azimuth=azimuth,
        distance=distance,
    )


def _uniform(low: float, high: float, batch: int, generator: torch.Generator) -> Tensor:
    u = torch.rand(batch, generator=generator, device=generator.device)
    return low + (high - low) * u


def _even_angles(batch: int, generator: torch.Generator) -> Tensor:
    """(B,) angles 2π / B apart from one uniform random offset (one draw from `generator`)."""
    offset = _uniform(0.0, 2.0 * math.pi, 1, generator)
    return offset + torch.arange(batch, device=generator.device, dtype=torch.float32) * (2.0 * math.pi / batch)


def sample_cameras(
    batch: int,
    generator: torch.Generator,
    ranges: CameraRanges = CameraRanges(),
    up_axis: str = "Y",
) -> Cameras:
    """`batch` random orbit cameras on `generator`'s device.

    Distance, fov and elevation are uniform in their ranges; azimuths are spread evenly
    (2 pi / batch apart) with one uniform random offset, so a batch always sees the shape
    from all around.
    """
    distance = _uniform(*ranges.distance, batch, generator)
    fov_y = torch.deg2rad(_uniform(*ranges.fov_y_deg, batch, generator))
    elevation = torch.deg2rad(_uniform(*ranges.elevation_deg, batch, generator))
    azimuth = torch.remainder(_even_angles(batch, generator), 2.0 * math.pi)
    return orbit_cameras(
        elevation, azimuth, distance, fov_y, ranges.near, ranges.far, up_axis, device=generator.device
    )


def cone_directions(axis: Tensor, theta: Tensor, phi: Tensor) -> Tensor:
    """(B, 3) unit vectors at angles `theta` (B,) from the unit `axis` (3,) and `phi` (B,) about
    it (radians), phi measured from a fixed vector perpendicular to the axis."""
    axis = axis.to(theta)
    helper = torch.zeros_like(axis)
    helper[int(torch.argmin(axis.abs()))] = 1.0
    first = torch.linalg.cross(axis, helper, dim=-1)
    first = first / first.norm()
    second = torch.linalg.cross(axis, first, dim=-1)
    around = torch.cos(phi)[:, None] * first + torch.sin(phi)[:, None] * second
    return torch.cos(theta)[:, None] * axis + torch.sin(theta)[:, None] * around


def cameras_along(directions: Tensor, distance, fov_y, near: float = 0.1, far: float = 100.0,
                  up_axis: str = "Y") -> Cameras:
    """`orbit_cameras` looking at the origin from `distance` along the unit `directions` (B, 3)."""
    if up_axis in _UP_ROTATIONS:
        directions = directions @ _up_rotation(up_axis, directions)  # the inverse rotation: back to the Y-up rig
    elevation = torch.asin(directions[:, 1].clamp(-1.0, 1.0))
    azimuth = torch.remainder(torch.atan2(directions[:, 0], directions[:, 2]), 2.0 * math.pi)
    return orbit_cameras(elevation, azimuth, distance, fov_y, near, far, up_axis, device=directions.device)


def sample_cone_cameras(
    batch: int,
    generator: torch.Generator,
    axis: Tensor,
    cone_deg: float,
    ranges: CameraRanges = CameraRanges(),
    wide_fraction: float = 0.0,
    wide_zoom: float = 1.0,
    up_axis: str = "Y",
) -> Cameras:
    """`batch` random cameras looking at the origin from inside the cone of `cone_deg` about
    `axis` (3,): distance and fov uniform in `ranges`, each view `wide_zoom` times further away
    with probability `wide_fraction` (the region seen in its context)."""
    # Uniform in area on the cap: cos θ uniform in [cos cone, 1]; φ spread evenly, as in sample_cameras.
    cos_theta = 1.0 - (1.0 - math.cos(math.radians(cone_deg))) * torch.rand(batch, generator=generator, device=generator.device)
    phi = _even_angles(batch, generator)
    directions = cone_directions(axis.to(generator.device), torch.acos(cos_theta.clamp(-1.0, 1.0)), phi)
    distance = _uniform(*ranges.distance, batch, generator)
    wide = torch.rand(batch, generator=generator, device=generator.device) < wide_fraction
    distance = torch.where(wide, distance * wide_zoom, distance)
    fov_y = torch.deg2rad(_uniform(*ranges.fov_y_deg, batch, generator))
    return cameras_along(directions, distance, fov_y, ranges.near, ranges.far, up_axis)


def to_clip(vertices: Tensor, cameras: Cameras) -> Tensor:
    """(V, 3) world-space points -> (B, V, 4) clip-space homogeneous coordinates."""
    homogeneous = torch.cat([vertices, torch.ones_like(vertices[:, :1])], dim=-1)
    return homogeneous @ cameras.mvp().to(vertices.dtype).transpose(1, 2)
