"""Volume rendering of an analytic sphere SDF: silhouettes, depth, normals, pruning, gradients."""

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from magicclay.field.hashgrid import HashGridConfig
from magicclay.field.sdf import FieldConfig, SDFField, SphereSDF
from magicclay.render.camera import orbit_cameras
from magicclay.render.volume import (NEUS, PRUNE_STRIDE, VOLSDF, MeshGuidedConfig, composite_weights, interval_alpha,
                                     neus_clear_level, pruning_sdf_bisected, render_mesh_guided, render_volume)

SPHERE_RADIUS = 0.5
DISTANCE = 2.0
RESOLUTION = 32
# A trained NeuS variance grows from θ₀ = 0.3 (s ≈ 20); s ≈ 150 gives near-binary silhouettes.
SHARP_THETA = 0.5
TINY_GRID = FieldConfig(grid=HashGridConfig(levels=4, log2_table_size=12, base_resolution=8), hidden_dim=16)


@pytest.fixture(scope="module")
def sphere_field():
    field = SDFField(TINY_GRID, bias=SphereSDF(SPHERE_RADIUS))
    field.neus_theta.data.fill_(SHARP_THETA)
    return field


@pytest.fixture(scope="module")
def cameras():
    return orbit_cameras(torch.tensor([0.0, 0.6]), torch.tensor([0.0, 2.0]), DISTANCE, math.radians(40.0))


def _analytic_silhouette(cameras, resolution):
    origins, directions = cameras.rays(resolution, resolution)
    closest = torch.linalg.cross(origins, directions, dim=-1).norm(dim=-1)
    return closest < SPHERE_RADIUS


def _iou(a, b):
    return ((a & b).sum() / (a | b).sum()).item()


# VolSDF's Laplace density leaks ~β·log(1/β) outside the zero set, a dilation of about half a
# pixel at this resolution, so its silhouette is checked for containment and a looser IoU.
@pytest.mark.parametrize("method,min_iou,max_outside", [(NEUS, 0.97, 0.05), (VOLSDF, 0.85, 0.1)])
def test_opacity_matches_analytic_silhouette(sphere_field, cameras, method, min_iou, max_outside):
    with torch.no_grad():
        images = render_volume(sphere_field, cameras, RESOLUTION, samples_per_ray=64, method=method,
                               bound_radius=1.0)
    silhouette = _analytic_silhouette(cameras, RESOLUTION)
    assert images["opacity"].shape == (2, RESOLUTION, RESOLUTION, 1)
    covered = images["opacity"][..., 0] > 0.5
    assert _iou(covered, silhouette) > min_iou
    assert covered[silhouette].all()
    # Opacity is ~1 well inside the silhouette, ~0 well outside.
    assert images["opacity"][silhouette].mean() > 0.95
    assert images["opacity"][~silhouette].mean() < max_outside


def test_depth_and_normal_at_image_centre(sphere_field, cameras):
    with torch.no_grad():
        images = render_volume(sphere_field, cameras, RESOLUTION, samples_per_ray=96, bound_radius=1.0)
    centre = RESOLUTION // 2
    depth = images["depth"][:, centre, centre] / images["opacity"][:, centre, centre, 0]
    spacing = 2.0 / 95
    torch.testing.assert_close(depth, torch.full((2,), DISTANCE - SPHERE_RADIUS), atol=3 * spacing, rtol=0)
    towards_camera = torch.nn.functional.normalize(cameras.eye, dim=-1)
    cosine = (images["normal"][:, centre, centre] * towards_camera).sum(-1)
    assert torch.all(cosine > 0.98)


def test_pruned_render_matches_full_render(sphere_field, cameras):
    with torch.no_grad():
        full = render_volume(sphere_field, cameras, 24, samples_per_ray=64, bound_radius=1.0)
    pruned = render_volume(sphere_field, cameras, 24, samples_per_ray=64, bound_radius=1.0, prune_weight=1e-4)
    for key in ("opacity", "rgb", "depth"):
        torch.testing.assert_close(pruned[key].detach(), full[key], atol=5e-3, rtol=0)
    assert pruned["sdf_gradient"].shape[0] < 0.5 * 2 * 24 * 24 * 64


def test_gradients_reach_field_and_variance(sphere_field, cameras):
    images = render_volume(sphere_field, cameras, 16, samples_per_ray=32, bound_radius=1.0)
    eikonal = (images["sdf_gradient"].norm(dim=-1) - 1).square().mean()
    loss = images["opacity"].mean() + images["rgb"].mean() + images["normal"].sum() + eikonal
    grads = torch.autograd.grad(loss, [sphere_field.neus_theta, sphere_field.residual.encoding.table,
                                       sphere_field.residual.sdf_head[-1].weight])
    assert all(torch.isfinite(g).all() and g.abs().sum() > 0 for g in grads)


def _sphere_hits(cameras, resolution=RESOLUTION, radius=SPHERE_RADIUS):
    """(depth (B,H,W), mask (B,H,W)): the exact ray/sphere hit distance, playing the mesh renderer's."""
    origins, directions = cameras.rays(resolution, resolution)
    b = (origins * directions).sum(-1)
    disc = b.square() - (origins.square().sum(-1) - radius**2)
    mask = disc > 0
    return torch.where(mask, -b - disc.clamp_min(0).sqrt(), 0.0), mask


def test_mesh_guided_render_of_sphere(sphere_field, cameras):
    depth, mask = _sphere_hits(cameras)
    images = render_mesh_guided(sphere_field, cameras, depth, mask, MeshGuidedConfig(intervals=2, spread=0.1))
    assert images["opacity"].shape == (2, RESOLUTION, RESOLUTION, 1)
    assert _iou(images["opacity"][..., 0] > 0.5, mask) > 0.95
    assert torch.all(images["opacity"][~mask] == 0)
    assert images["sdf_gradient"].shape == (int(mask.sum()) * 3, 3)


@pytest.mark.parametrize("normalized", [False, True])
def test_mesh_guided_window_at_the_starting_sharpness(cameras, normalized):
    # At θ₀ = 0.3 (s ≈ 20) the window of ±0.1 holds a fraction of each ray's opacity; with its
    # weights normalised, every covered pixel is opaque and its normal unit, as in a full render.
    field = SDFField(TINY_GRID, bias=SphereSDF(SPHERE_RADIUS))
    depth, mask = _sphere_hits(cameras)
    with torch.no_grad():
        images = render_mesh_guided(field, cameras, depth, mask, MeshGuidedConfig(4, 0.1, normalized))
    opacity, normal = images["opacity"][mask][:, 0], images["normal"][mask].norm(dim=-1)
    if normalized:
        assert torch.allclose(opacity, torch.ones_like(opacity), atol=1e-5)
        assert normal.min() > 0.97
    else:
        assert opacity.mean() < 0.8 and opacity.min() < 0.5
    assert torch.all(images["opacity"][~mask] == 0)


def test_reference_loss_on_the_mesh_guided_render_barely_rewards_growth(cameras):
    # Reference guidance compares this render with the target's raster (opacity 1, unit normals)
    # on the pixels the mesh covers. With the window alone, a sphere 2% larger than the target
    # scores far better than the target itself, so the guidance grows the SDF past the mesh;
    # normalised, growing gains nothing (measured: 28.4 against −0.03).
    depth, mask = _sphere_hits(cameras)
    origins, directions = cameras.rays(RESOLUTION, RESOLUTION)
    target_normal = torch.nn.functional.normalize(origins + depth[..., None] * directions, dim=-1) * mask[..., None]

    def loss(radius, normalized):
        field = SDFField(TINY_GRID, bias=SphereSDF(radius))
        with torch.no_grad():
            images = render_mesh_guided(field, cameras, depth, mask, MeshGuidedConfig(4, 0.1, normalized))
        return float((images["opacity"][..., 0] - mask.float()).square().sum() + (images["normal"] - target_normal).square().sum())

    gain = {n: loss(SPHERE_RADIUS, n) - loss(1.02 * SPHERE_RADIUS, n) for n in (False, True)}
    assert gain[False] > 10.0
    assert abs(gain[True]) < 0.02 * gain[False]


def test_normalized_window_passes_gradients_to_the_field(sphere_field, cameras):
    depth, mask = _sphere_hits(cameras, 16)
    images = render_mesh_guided(sphere_field, cameras, depth, mask, MeshGuidedConfig(4, 0.1, normalized=True))
    loss = images["normal"].sum() + images["rgb"].mean()
    grads = torch.autograd.grad(loss, [sphere_field.neus_theta, sphere_field.residual.encoding.table])
    assert all(torch.isfinite(g).all() and g.abs().sum() > 0 for g in grads)


def test_neus_alpha_of_a_step_through_the_surface():
    # One interval from f = +a to f = -a: α = 1 - σ(-sa)/σ(sa).
    inv_s = torch.tensor(20.0)
    sdf = torch.tensor([[0.1, -0.1]])
    alpha = interval_alpha(sdf, torch.tensor([[0.0, 0.2]]), inv_s, NEUS)
    expected = 1 - torch.sigmoid(torch.tensor(-2.0)) / torch.sigmoid(torch.tensor(2.0))
    torch.testing.assert_close(alpha[0, 0], expected, atol=1e-4, rtol=0)
    weights = composite_weights(torch.tensor([[0.5, 0.5, 1.0]]))
    torch.testing.assert_close(weights, torch.tensor([[0.5, 0.25, 0.25]]))


@pytest.mark.cuda
def test_cuda_render_matches_cpu(sphere_field, cameras):
    with torch.no_grad():
        cpu = render_volume(sphere_field, cameras, 16, samples_per_ray=32, bound_radius=1.0)
        cuda_field = SDFField(TINY_GRID, bias=SphereSDF(SPHERE_RADIUS))
        cuda_field.load_state_dict(sphere_field.state_dict())
        cuda = render_volume(cuda_field.cuda(), cameras.to("cuda"), 16, samples_per_ray=32, bound_radius=1.0)
    for key in ("opacity", "rgb", "depth", "normal"):
        torch.testing.assert_close(cuda[key].cpu(), cpu[key], atol=1e-4, rtol=1e-4)


def test_default_bounds_are_the_field_box(sphere_field, cameras):
    # The eyes sit on the box face (distance 2 = box_max), so rays start at t = 0.
    with torch.no_grad():
        images = render_volume(sphere_field, cameras, 16, samples_per_ray=128)
    silhouette = _analytic_silhouette(cameras, 16)
    assert _iou(images["opacity"][..., 0] > 0.5, silhouette) > 0.9


@settings(max_examples=200, deadline=None)
@given(st.floats(5.0, 500.0), st.floats(0.0, 3.0), st.floats(0.0, 3.0))
def test_intervals_above_the_clear_level_carry_under_half_the_pruning_weight(inv_s, above_a, above_b):
    inv_s = torch.tensor(inv_s)
    level = neus_clear_level(inv_s, 1e-4)
    sdf = (level + torch.tensor([[above_a, above_b]])).float()
    assert interval_alpha(sdf, torch.tensor([[0.0, 0.1]]), inv_s).item() < 0.5e-4


def _stratified_samples(cameras, samples, seed):
    origins, directions = (x.reshape(-1, 3) for x in cameras.rays(24, 24))
    steps = torch.linspace(0.0, 1.0, samples).expand(origins.shape[0], -1)
    jitter = torch.rand(steps.shape, generator=torch.Generator().manual_seed(seed))
    t = 1.0 + 2.0 * (steps + (jitter - 0.5) / (samples - 1)).clamp(0.0, 1.0).sort(1).values
    return origins[:, None] + t[..., None] * directions[:, None], t


# The share of samples read: a soft field's band (s ≈ 20) covers most of these rays.
@pytest.mark.parametrize("theta, most_read", [(0.3, 1.0), (SHARP_THETA, 0.8)])
def test_bisected_pruning_keeps_the_intervals_that_every_sample_keeps(cameras, theta, most_read):
    # A sphere with a residual whose gradient stays well inside the pass's Lipschitz bound.
    field = SDFField(TINY_GRID, bias=SphereSDF(SPHERE_RADIUS))
    field.neus_theta.data.fill_(theta)
    torch.nn.init.normal_(field.residual.sdf_head[-1].weight, std=0.02)
    points, t = _stratified_samples(cameras, 32, seed=2)
    counted = []
    every_sample = field.pruning_sdf

    def counting(query, half_extent):
        counted.append(query.shape[0])
        return every_sample(query, half_extent)

    with torch.no_grad():
        full = every_sample(points.reshape(-1, 3), 1.0).reshape(t.shape)
        field.pruning_sdf = counting
        bisected = pruning_sdf_bisected(field, points, t, 1e-4, 1.0)
    keep = [composite_weights(interval_alpha(sdf, t, field.inv_s)) > 1e-4 for sdf in (full, bisected)]
    assert keep[0].any() and torch.equal(keep[0], keep[1])
    assert sum(counted) < most_read * t.numel()
    read = bisected == full
    assert read[:, ::PRUNE_STRIDE].all()


def test_pruning_sdf_reads_the_bias_from_its_cache(sphere_field):
    points = torch.rand(500, 3, generator=torch.Generator().manual_seed(1)) * 2 - 1
    with torch.no_grad():
        exact = sphere_field.sdf(points)
    # Trilinear interpolation of |x| - r on a 2/127 grid: the error is largest near the centre.
    torch.testing.assert_close(sphere_field.pruning_sdf(points, 1.0), exact, atol=2e-2, rtol=0)
    far = points[points.norm(dim=-1) > 0.3]
    torch.testing.assert_close(sphere_field.pruning_sdf(far, 1.0), sphere_field.sdf(far).detach(), atol=1e-3, rtol=0)
