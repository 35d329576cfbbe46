"""Fitting an SDF to Spot: surface error, sign, bias/residual construction, normals, mesh-guided IoU."""

import math

import pytest
import torch
import trimesh

from magicclay.field.fit import FitConfig, fit_sdf, sample_surface
from magicclay.field.hashgrid import HashGridConfig
from magicclay.field.sdf import FieldConfig
from magicclay.render.camera import orbit_cameras
from magicclay.render.mesh_renderer import face_normals, render_mesh
from magicclay.render.volume import MeshGuidedConfig, render_mesh_guided
from tests.conftest import shared_data

# A smaller table and a short schedule keep the fixture to seconds; the thresholds are the
# acceptance ones of the full configuration.
TEST_FIT = FitConfig(field=FieldConfig(grid=HashGridConfig(log2_table_size=16)), steps=150,
                     pool_size=1 << 14, surface_batch=2048, pool_batch=2048, normal_batch=512)
SURFACE_TOLERANCE = 0.01
SIGN_ACCURACY = 0.99
MIN_IOU = 0.95
HALF_EXTENT = 1.0


@pytest.fixture(scope="module")
def spot():
    mesh = trimesh.load(shared_data("spot", "spot_triangulated.obj"), force="mesh", process=False)
    vertices = torch.tensor(mesh.vertices, dtype=torch.float32)
    centre = (vertices.amax(0) + vertices.amin(0)) / 2
    scale = HALF_EXTENT / ((vertices.amax(0) - vertices.amin(0)).max() / 2)
    mesh.apply_translation(-centre.numpy())
    mesh.apply_scale(scale.item())
    return mesh, torch.tensor(mesh.vertices, dtype=torch.float32), torch.tensor(mesh.faces, dtype=torch.int64)


@pytest.fixture(scope="module")
def fitted(spot):
    _, vertices, faces = spot
    # The networks' initial weights come from torch's global generator, which a module fixture
    # would otherwise inherit from whichever test ran before it in this process.
    torch.manual_seed(0)
    return fit_sdf(vertices, faces, TEST_FIT, torch.Generator().manual_seed(0))


def _diagonal(vertices):
    return (vertices.amax(0) - vertices.amin(0)).norm().item()


def test_surface_error_within_one_percent_of_diagonal(spot, fitted):
    _, vertices, faces = spot
    surface = sample_surface(vertices, faces, 20000, torch.Generator().manual_seed(5))
    with torch.no_grad():
        error = fitted.sdf(surface).abs().max().item()
    assert error <= SURFACE_TOLERANCE * _diagonal(vertices)


def test_sign_correct_at_random_points_around_the_mesh(spot, fitted):
    mesh, vertices, _ = spot
    padding = 0.1 * _diagonal(vertices)
    low, high = vertices.amin(0) - padding, vertices.amax(0) + padding
    points = low + (high - low) * torch.rand(20000, 3, generator=torch.Generator().manual_seed(6))
    inside = torch.tensor(mesh.contains(points.numpy()))
    assert 0.05 < inside.float().mean() < 0.95
    with torch.no_grad():
        accuracy = ((fitted.sdf(points) < 0) == inside).float().mean().item()
    assert accuracy >= SIGN_ACCURACY


def test_field_is_frozen_bias_plus_zero_residual(fitted):
    points = torch.rand(100, 3) * 2 - 1
    with torch.no_grad():
        torch.testing.assert_close(fitted.sdf(points), fitted.bias(points))
        torch.testing.assert_close(fitted.residual.sdf(points), torch.zeros(100))
    assert not any(p.requires_grad for p in fitted.bias.parameters())
    trainable = {id(p) for p in fitted.parameters() if p.requires_grad}
    grouped = {id(p) for group in fitted.param_groups() for p in group["params"]}
    assert trainable == grouped
    # The residual must still learn: its output layer receives gradient.
    fitted.sdf(points).sum().backward()
    assert fitted.residual.sdf_head[-1].weight.grad.abs().sum() > 0
    fitted.zero_grad(set_to_none=True)


@pytest.mark.parametrize("method", ["analytic", "finite_difference"])
def test_normals_follow_the_mesh(spot, fitted, method):
    _, vertices, faces = spot
    face = torch.randint(faces.shape[0], (2000,), generator=torch.Generator().manual_seed(7))
    centroids = vertices[faces[face]].mean(1)
    with torch.no_grad():
        _, gradient = fitted.sdf_and_gradient(centroids, method=method)
    cosine = (torch.nn.functional.normalize(gradient, dim=-1) * face_normals(vertices, faces)[face]).sum(-1)
    assert cosine.median() > 0.95
    assert (cosine > 0.5).float().mean() > 0.95


# At θ₀ = 0.3 (s ≈ 20) NeuS opacity over a ±0.1 window passes 1/2 only where the ray meets
# the surface at |cos| > 0.35: the blurry "stage 1" of the paper's initialisation, which its
# consistency warm-up sharpens. The IoU is checked at a warmed-up s ≈ 150 (θ = 0.5).
# With the authors' two intervals the crossing sits on the shared sample t, and where a thin
# part (ear, horn) is left within 0.1 the second interval sees no crossing, so opacity is ~1/2
# there: measured IoU ≈ 0.95 with two intervals, ≈ 0.977 with four over the same spread.
@pytest.mark.parametrize("intervals,min_iou", [(4, MIN_IOU), (2, 0.92)])
def test_mesh_guided_render_matches_mesh_opacity(spot, fitted, intervals, min_iou):
    _, vertices, faces = spot
    cameras = orbit_cameras(torch.tensor([10.0, 40.0]).deg2rad(), torch.tensor([30.0, 200.0]).deg2rad(),
                            3.0, math.radians(50.0))
    with torch.no_grad():
        mesh_images = render_mesh(vertices, faces, cameras, 64)
    mask = mesh_images["face_id"] >= 0
    theta = fitted.neus_theta.detach().clone()
    fitted.neus_theta.data.fill_(0.5)
    try:
        sdf_images = render_mesh_guided(fitted, cameras, mesh_images["depth"], mask,
                                        MeshGuidedConfig(intervals=intervals, spread=0.1))
    finally:
        fitted.neus_theta.data.copy_(theta)
    covered = sdf_images["opacity"][..., 0] > 0.5
    iou = ((covered & mask).sum() / (covered | mask).sum()).item()
    assert iou >= min_iou
