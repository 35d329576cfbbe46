import math

import pytest
import torch

from magicclay.render.camera import orbit_cameras, to_clip
from magicclay.render.raster import (
    antialias,
    antialias_topology,
    interpolate,
    rasterize,
    texture,
    triangle_barycentrics,
)
from tests.render.helpers import embree_hits, icosphere, spot


def _clip_quad(xy_min, xy_max, w=1.0, z=0.0, dtype=torch.float32):
    """Two triangles covering an axis-aligned NDC rectangle at constant depth."""
    (x0, y0), (x1, y1) = xy_min, xy_max
    corners = torch.tensor([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=dtype)
    pos = torch.cat([corners * w, torch.full((4, 1), z * w, dtype=dtype), torch.full((4, 1), w, dtype=dtype)], -1)
    return pos[None], torch.tensor([[0, 1, 2], [0, 2, 3]])


# --------------------------------------------------------------------------- rasterize


@pytest.mark.parametrize("mesh_fn", [icosphere, spot], ids=["icosphere", "spot"])
def test_rasterize_matches_embree(mesh_fn):
    verts, faces = mesh_fn()
    cams = orbit_cameras(torch.tensor([0.4, -0.15]), torch.tensor([0.7, 2.6]), torch.tensor([2.1, 2.4]),
                         torch.tensor([math.radians(50), math.radians(65)]))
    size = 96
    rast = rasterize(to_clip(verts, cams), faces, (size, size)).flip(1)  # row 0 = top, like rays
    origins, dirs = cams.rays(size, size)
    for view in range(2):
        ids, bary = embree_hits(verts, faces, origins[view].reshape(-1, 3), dirs[view].reshape(-1, 3))
        ours = rast[view, ..., 3].reshape(-1).long() - 1
        covered = (ids >= 0) | (ours >= 0)
        agree = ids[covered] == ours[covered]
        assert covered.sum() > 1000
        assert agree.float().mean() >= 0.999
        both = (ids >= 0) & (ids == ours)
        uv = rast[view, ..., :2].reshape(-1, 2)[both].double()
        assert (uv - bary[both, :2]).abs().max() < 1e-3


def test_rasterize_contract_on_a_quad():
    pos, tri = _clip_quad((-0.5, -0.25), (0.5, 0.75), w=2.0, z=0.3)
    rast = rasterize(pos, tri, (8, 8))
    assert rast.shape == (1, 8, 8, 4) and rast.dtype == torch.float32
    centres = (torch.arange(8) + 0.5) / 4 - 1
    inside = ((centres[:, None] > -0.25) & (centres[:, None] < 0.75)) & ((centres[None] > -0.5) & (centres[None] < 0.5))
    # Row r has NDC y = centres[r] (row 0 = bottom), column c has x = centres[c].
    assert torch.equal(rast[0, ..., 3] > 0, inside)
    assert torch.all(rast[0][~inside] == 0)
    torch.testing.assert_close(rast[0, ..., 2][inside], torch.full((int(inside.sum()),), 0.3))
    assert set(rast[0, ..., 3][inside].tolist()) == {1.0, 2.0}
    # Barycentrics reconstruct the pixel centre.
    u, v = rast[0, ..., 0], rast[0, ..., 1]
    weights = torch.stack([u, v, 1 - u - v], -1)
    corners = pos[0, :, :2] / pos[0, :, 3:]
    face = rast[0, ..., 3].long().clamp(min=1) - 1
    xy = (weights[..., None] * corners[tri[face]]).sum(-2)
    grid_y, grid_x = torch.meshgrid(centres, centres, indexing="ij")
    torch.testing.assert_close(xy[inside], torch.stack([grid_x, grid_y], -1)[inside], atol=1e-6, rtol=0)


def test_rasterize_is_watertight_on_pixel_aligned_grid():
    # A fan-and-grid mesh whose vertices sit exactly on pixel centres and edges.
    n = 9
    xs = torch.linspace(-1.0, 1.0, n)
    gy, gx = torch.meshgrid(xs, xs, indexing="ij")
    jitter = torch.rand(n, n) * 0.5
    pos = torch.stack([gx.reshape(-1), gy.reshape(-1), jitter.reshape(-1) - 0.25, torch.ones(n * n)], -1)
    idx = torch.arange(n * n).view(n, n)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, 1:], idx[1:, :-1]
    faces = torch.cat([torch.stack([a, b, c], -1), torch.stack([a, c, d], -1)]).reshape(-1, 3)
    rast = rasterize(pos[None], faces, (16, 16))
    assert bool((rast[..., 3] > 0).all())


def test_near_plane_is_clipped_per_pixel():
    # A ground plane that passes under and behind the camera.
    cams = orbit_cameras(0.0, 0.0, 2.0, math.radians(90), near=0.5, far=50.0)
    ground_y = -0.3
    verts = torch.tensor([[-40.0, ground_y, -40.0], [40.0, ground_y, -40.0], [40.0, ground_y, 40.0],
                          [-40.0, ground_y, 40.0]])
    faces = torch.tensor([[0, 2, 1], [0, 3, 2]])
    size = 32
    rast = rasterize(to_clip(verts, cams), faces, (size, size)).flip(1)
    origins, dirs = cams.rays(size, size)
    t = (ground_y - origins[0, ..., 1]) / dirs[0, ..., 1]
    view_depth = t * -(dirs[0] @ cams.world_to_cam[0, 2, :3])  # distance along the optical axis
    expected = (t > 0) & (view_depth >= 0.5) & (view_depth <= 50.0)
    margin = (view_depth - 0.5).abs() > 1e-3
    assert torch.equal((rast[0, ..., 3] > 0)[margin], expected[margin])
    assert bool(expected.any()) and bool((~expected).any())


def test_triangles_behind_the_camera_are_invisible():
    cams = orbit_cameras(0.0, 0.0, 2.0, 1.0)
    verts = torch.tensor([[-1.0, -1.0, 3.0], [1.0, -1.0, 3.0], [0.0, 1.0, 3.0]])
    rast = rasterize(to_clip(verts, cams), torch.tensor([[0, 1, 2]]), (16, 16))
    assert torch.all(rast == 0)


def test_degenerate_triangles_cover_nothing():
    pos = torch.tensor([[[-0.9, -0.9, 0.0, 1.0], [0.0, 0.0, 0.0, 1.0], [0.9, 0.9, 0.0, 1.0],
                         [0.2, 0.2, 0.0, 1.0]]])
    faces = torch.tensor([[0, 1, 2], [3, 3, 3], [0, 2, 2]])
    assert torch.all(rasterize(pos, faces, (16, 16)) == 0)


def test_rasterize_batches_independently():
    verts, faces = icosphere(2)
    cams = orbit_cameras(torch.tensor([0.1, 0.9]), torch.tensor([0.3, -1.2]), 2.5, 0.9)
    both = rasterize(to_clip(verts, cams), faces, (24, 20))
    for view in range(2):
        single = rasterize(to_clip(verts, cams[view]), faces, (24, 20))
        torch.testing.assert_close(both[view], single[0])


def test_barycentric_recompute_gradcheck():
    gen = torch.Generator().manual_seed(1)
    corners = torch.rand(5, 3, 4, generator=gen, dtype=torch.float64) * 0.6 - 0.3
    corners[..., 3] = 1.0 + torch.rand(5, 3, generator=gen, dtype=torch.float64)
    ndc = (corners[:, :, :2] / corners[:, :, 3:]).mean(1)
    corners.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda c: triangle_barycentrics(c, ndc), (corners,))


def test_rasterize_gradcheck_through_the_zbuffer():
    verts, faces = icosphere(1)
    cams = orbit_cameras(0.3, 0.5, 2.5, 0.8)
    pos = to_clip(verts.double(), cams).detach().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda p: rasterize(p, faces, (10, 10))[..., :3], (pos,), fast_mode=True)


def test_rasterize_barycentrics_are_perspective_correct():
    # A slanted quad: perspective-correct barycentrics interpolate world position exactly.
    cams = orbit_cameras(0.2, 0.4, 2.2, 1.0)
    verts = torch.tensor([[-1.0, -1.0, -0.8], [1.0, -1.0, 0.9], [1.0, 1.0, 0.9], [-1.0, 1.0, -0.8]])
    faces = torch.tensor([[0, 1, 2], [0, 2, 3]])
    size = 32
    rast = rasterize(to_clip(verts, cams), faces, (size, size))
    points = interpolate(verts, rast, faces).flip(1)
    origins, dirs = cams.rays(size, size)
    covered = (rast.flip(1)[..., 3] > 0)[0]
    offset = points[0] - origins[0]
    along = (offset * dirs[0]).sum(-1, keepdim=True)
    # Interpolated points lie on the pixel rays.
    torch.testing.assert_close((offset - along * dirs[0])[covered], torch.zeros(int(covered.sum()), 3),
                               atol=1e-5, rtol=0)


# --------------------------------------------------------------------------- interpolate


def test_interpolate_gradcheck():
    verts, faces = icosphere(1)
    cams = orbit_cameras(0.3, 0.5, 2.5, 0.8)
    rast = rasterize(to_clip(verts.double(), cams), faces, (10, 10))
    attr = torch.rand(1, verts.shape[0], 2, dtype=torch.float64, requires_grad=True)
    rast_in = rast.detach().clone().requires_grad_(True)

    def fn(a, r):
        return interpolate(a, torch.cat([r[..., :2], rast[..., 2:]], -1), faces)

    assert torch.autograd.gradcheck(fn, (attr, rast_in))


def test_interpolate_batched_and_shared_attributes():
    verts, faces = icosphere(1)
    cams = orbit_cameras(torch.tensor([0.1, 0.5]), torch.tensor([0.0, 1.0]), 2.5, 0.8)
    rast = rasterize(to_clip(verts, cams), faces, (16, 16))
    attr = torch.rand(verts.shape[0], 3)
    shared = interpolate(attr, rast, faces)
    batched = interpolate(torch.stack([attr, 2 * attr]), rast, faces)
    assert shared.shape == (2, 16, 16, 3)
    torch.testing.assert_close(batched[0], shared[0])
    torch.testing.assert_close(batched[1], 2 * shared[1])
    assert torch.all(shared[rast[..., 3] == 0] == 0)


# --------------------------------------------------------------------------- antialias


def _coverage(scale, verts, faces, cams, size):
    pos = to_clip(verts * scale, cams)
    rast = rasterize(pos, faces, (size, size))
    mask = (rast[..., 3:] > 0).to(pos.dtype)
    return antialias(mask, rast, pos, faces).sum()


# Coarse faces span many pixels; fine ones are sub-pixel slivers along the outline.
TESSELLATIONS = pytest.mark.parametrize("subdivisions", [1, 4], ids=["coarse", "fine"])


@TESSELLATIONS
def test_antialias_coverage_gradient_matches_supersampled_difference(subdivisions):
    verts, faces = icosphere(subdivisions)
    cams = orbit_cameras(0.35, 0.6, 2.6, math.radians(45))
    size, supersample, step = 32, 16, 0.01
    scale = torch.tensor(0.9, dtype=torch.float64, requires_grad=True)
    _coverage(scale, verts.double(), faces, cams, size).backward()
    fine = size * supersample
    with torch.no_grad():
        plus = _coverage(torch.tensor(0.9 + step), verts, faces, cams, fine)
        minus = _coverage(torch.tensor(0.9 - step), verts, faces, cams, fine)
    reference = (plus - minus) / (2 * step) / supersample ** 2
    assert reference > 0
    assert abs(scale.grad.item() - reference.item()) <= 0.25 * reference.item()


@TESSELLATIONS
def test_antialias_coverage_approximates_box_filtered_coverage(subdivisions):
    verts, faces = icosphere(subdivisions)
    cams = orbit_cameras(0.35, 0.6, 2.6, math.radians(45))
    pos = to_clip(verts, cams)
    size, supersample = 32, 16
    rast = rasterize(pos, faces, (size, size))
    hard = (rast[..., 3:] > 0).float()
    soft = antialias(hard, rast, pos, faces)
    fine = (rasterize(pos, faces, (size * supersample,) * 2)[..., 3] > 0).float()
    box = torch.nn.functional.avg_pool2d(fine[:, None], supersample)[:, 0, ..., None]
    assert (soft - box).abs().sum() < 0.5 * (hard - box).abs().sum()
    assert abs(soft.sum() - box.sum()) / box.sum() < 0.01
    assert soft.min() >= 0 and soft.max() <= 1


def test_antialias_leaves_interior_untouched_and_passes_colour_gradients():
    verts, faces = icosphere(2)
    cams = orbit_cameras(0.2, 0.3, 2.5, 0.9)
    pos = to_clip(verts, cams)
    rast = rasterize(pos, faces, (32, 32))
    color = torch.rand(1, 32, 32, 3, requires_grad=True)
    out = antialias(color, rast, pos, faces, topology=antialias_topology(faces))
    covered = rast[..., 3] > 0
    interior = covered.clone()
    interior[:, 1:] &= covered[:, :-1]
    interior[:, :-1] &= covered[:, 1:]
    interior[:, :, 1:] &= covered[:, :, :-1]
    interior[:, :, :-1] &= covered[:, :, 1:]
    torch.testing.assert_close(out[interior], color[interior])
    assert not torch.equal(out, color)
    out.sum().backward()
    assert color.grad is not None and color.grad.abs().sum() > 0


def test_antialias_topology_pairs_faces_symmetrically():
    verts, faces = icosphere(2)
    topo = antialias_topology(faces)
    assert topo.shape == faces.shape and bool((topo >= 0).all())
    face_idx = torch.arange(faces.shape[0])[:, None].expand_as(topo)
    back = topo[topo]  # (F, 3, 3): neighbours of each neighbour
    assert bool((back == face_idx[..., None]).any(-1).all())
    open_topo = antialias_topology(torch.tensor([[0, 1, 2], [0, 2, 3]]))
    assert open_topo.tolist() == [[-1, -1, 1], [0, -1, -1]]


# --------------------------------------------------------------------------- texture


def test_texture_reproduces_texels_at_centres():
    tex = torch.rand(1, 5, 7, 3)
    rows, cols = torch.meshgrid(torch.arange(5), torch.arange(7), indexing="ij")
    uv = torch.stack([(cols + 0.5) / 7, (rows + 0.5) / 5], -1)[None]
    for filter_mode in ("linear", "nearest"):
        for boundary in ("wrap", "clamp", "zero"):
            torch.testing.assert_close(texture(tex, uv, filter_mode, boundary), tex, atol=1e-6, rtol=0)


def test_texture_wrap_blends_across_the_seam_and_has_gradients():
    tex = torch.rand(1, 4, 6, 2, requires_grad=True)
    uv = torch.tensor([[[[0.0, 0.5 / 4], [1.25, 1.5 / 4]]]])
    out = texture(tex, uv)
    torch.testing.assert_close(out[0, 0, 0], 0.5 * (tex[0, 0, 0] + tex[0, 0, 5]))
    torch.testing.assert_close(out[0, 0, 1], tex[0, 1, 1])
    out.sum().backward()
    assert tex.grad.abs().sum() > 0


def test_a_wrapped_texture_sampled_again_sees_its_changes():
    tex = torch.rand(1, 4, 6, 3)
    uv = torch.rand(2, 3, 3, 2) * 3 - 1
    first = texture(tex, uv)
    assert torch.equal(texture(tex, uv), first)
    assert torch.equal(texture(tex[0][None], uv), first)  # another view of the same memory
    tex.mul_(0.5)
    torch.testing.assert_close(texture(tex, uv), 0.5 * first)
    fresh = torch.rand(1, 4, 6, 3)
    torch.testing.assert_close(texture(fresh, uv), texture(fresh.clone(), uv))


def test_backend_selection_is_checked():
    pos, tri = _clip_quad((-0.5, -0.5), (0.5, 0.5))
    with pytest.raises(ValueError):
        rasterize(pos, tri, (4, 4), backend="opengl")
    with pytest.raises(RuntimeError):
        rasterize(pos, tri, (4, 4), backend="nvdiffrast")  # CPU tensors never reach nvdiffrast


# --------------------------------------------------------------------------- cuda


@pytest.mark.cuda
def test_torch_backend_on_cuda_matches_cpu():
    verts, faces = icosphere(2)
    cams = orbit_cameras(0.3, 0.5, 2.5, 0.8)
    cpu = rasterize(to_clip(verts, cams), faces, (32, 32), backend="torch")
    gpu = rasterize(to_clip(verts.cuda(), cams.to("cuda")), faces.cuda(), (32, 32), backend="torch")
    assert torch.equal(cpu[..., 3], gpu[..., 3].cpu())
    torch.testing.assert_close(cpu, gpu.cpu(), atol=1e-4, rtol=0)
    attr = torch.rand(verts.shape[0], 3)
    torch.testing.assert_close(interpolate(attr, cpu, faces), interpolate(attr.cuda(), gpu, faces.cuda(),
                                                                          backend="torch").cpu(), atol=1e-4, rtol=0)


@pytest.mark.cuda
def test_auto_backend_on_cuda_agrees_with_torch_backend():
    verts, faces = icosphere(3)
    cams = orbit_cameras(0.3, 0.5, 2.5, 0.8).to("cuda")
    pos = to_clip(verts.cuda(), cams)
    ours = rasterize(pos, faces.cuda(), (64, 64), backend="torch")
    auto = rasterize(pos, faces.cuda(), (64, 64))
    agree = (ours[..., 3] == auto[..., 3]).float().mean()
    assert agree > 0.999
