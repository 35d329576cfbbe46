import math

import pytest
import torch

from magicclay.render.camera import CameraRanges, orbit_cameras, sample_cameras, to_clip


def _ndc(points, cameras):
    clip = to_clip(points, cameras)
    return clip[..., :3] / clip[..., 3:]


@pytest.mark.parametrize("up_axis", ["Y", "Z"])
def test_orbit_frame_is_rigid_and_looks_at_origin(up_axis):
    elevation = torch.tensor([-0.2, 0.0, 0.7, math.pi / 2])
    azimuth = torch.tensor([0.0, 1.0, -2.5, 0.3])
    cams = orbit_cameras(elevation, azimuth, 2.2, math.radians(50), up_axis=up_axis)
    rotation = cams.world_to_cam[:, :3, :3]
    eye_identity = torch.eye(3).expand(4, 3, 3)
    torch.testing.assert_close(rotation @ rotation.transpose(1, 2), eye_identity, atol=1e-6, rtol=0)
    torch.testing.assert_close(torch.linalg.det(rotation), torch.ones(4), atol=1e-6, rtol=0)
    torch.testing.assert_close(cams.eye.norm(dim=-1), torch.full((4,), 2.2))
    origin_ndc = _ndc(torch.zeros(1, 3), cams)[:, 0, :2]
    torch.testing.assert_close(origin_ndc, torch.zeros(4, 2), atol=1e-6, rtol=0)
    # The eye sits at world_to_cam's origin.
    eye_h = torch.cat([cams.eye, torch.ones(4, 1)], dim=-1)
    torch.testing.assert_close((cams.world_to_cam @ eye_h[:, :, None])[:, :3, 0], torch.zeros(4, 3), atol=1e-6, rtol=0)


@pytest.mark.parametrize("up_axis", ["Y", "Z"])
def test_world_up_is_image_up_and_azimuth_zero_is_front(up_axis):
    up = torch.tensor([[0.0, 1.0, 0.0]]) if up_axis == "Y" else torch.tensor([[0.0, 0.0, 1.0]])
    front = torch.tensor([0.0, 0.0, 1.0]) if up_axis == "Y" else torch.tensor([0.0, -1.0, 0.0])
    cams = orbit_cameras(0.0, 0.0, 2.0, 1.0, up_axis=up_axis)
    assert _ndc(up * 0.5, cams)[0, 0, 1] > 0.1
    torch.testing.assert_close(cams.eye[0], 2.0 * front)


def test_rays_pass_through_pixel_centres_row_zero_on_top():
    cams = orbit_cameras(torch.tensor([0.3, -0.1]), torch.tensor([0.4, 2.0]), 2.5, math.radians(45), aspect=1.5)
    height, width = 5, 7
    origins, dirs = cams.rays(height, width)
    assert origins.shape == dirs.shape == (2, height, width, 3)
    torch.testing.assert_close(dirs.norm(dim=-1), torch.ones(2, height, width))
    points = origins + 1.7 * dirs
    ndc = torch.stack([_ndc(points[b].reshape(-1, 3), cams[b])[0] for b in range(2)]).reshape(2, height, width, 3)
    cols = (torch.arange(width) + 0.5) * 2.0 / width - 1.0
    rows = 1.0 - (torch.arange(height) + 0.5) * 2.0 / height
    torch.testing.assert_close(ndc[..., 0], cols.expand(2, height, width), atol=1e-5, rtol=0)
    torch.testing.assert_close(ndc[..., 1], rows[:, None].expand(2, height, width), atol=1e-5, rtol=0)


def test_sample_cameras_ranges_spread_and_determinism():
    ranges = CameraRanges()
    cams = sample_cameras(64, torch.Generator().manual_seed(3), ranges)
    again = sample_cameras(64, torch.Generator().manual_seed(3), ranges)
    torch.testing.assert_close(cams.world_to_cam, again.world_to_cam)
    assert len(cams) == 64
    assert cams.distance.min() >= 2.0 and cams.distance.max() <= 2.5
    assert cams.fov_y.min() >= math.radians(40) and cams.fov_y.max() <= math.radians(70)
    assert cams.elevation.min() >= math.radians(-10) and cams.elevation.max() <= math.radians(90)
    gaps = torch.diff(torch.sort(cams.azimuth).values)
    torch.testing.assert_close(gaps, torch.full_like(gaps, 2 * math.pi / 64), atol=1e-5, rtol=0)


def test_orbit_parameters_broadcast_to_the_batch():
    cams = orbit_cameras(torch.tensor([0.2]), torch.tensor([0.0, 1.0, 2.0]), 2.0, torch.tensor(0.8))
    assert all(t.shape[0] == 3 for t in (cams.world_to_cam, cams.projection, cams.eye, cams.fov_y, cams.elevation))
    with pytest.raises(ValueError):
        orbit_cameras(torch.tensor([0.1, 0.2]), torch.tensor([0.0, 1.0, 2.0]), 2.0, 0.8)


def test_projection_depth_maps_near_far_to_clip_range():
    cams = orbit_cameras(0.0, 0.0, 3.0, 1.0, near=0.5, far=10.0)
    # Points on the optical axis at the near and far planes.
    points = torch.tensor([[0.0, 0.0, 2.5], [0.0, 0.0, -7.0]])
    torch.testing.assert_close(_ndc(points, cams)[0, :, 2], torch.tensor([-1.0, 1.0]), atol=1e-5, rtol=0)


@pytest.mark.cuda
def test_cameras_on_cuda():
    cams = sample_cameras(2, torch.Generator(device="cuda").manual_seed(0))
    assert cams.eye.is_cuda
    origins, dirs = cams.rays(4, 4)
    assert dirs.is_cuda
    assert cams.to("cpu").mvp().device.type == "cpu"
