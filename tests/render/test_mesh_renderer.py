import math

import pytest
import torch

from magicclay.render.camera import orbit_cameras
from magicclay.render.mesh_renderer import (
    MeshColors,
    MeshTexture,
    mesh_color_lookup,
    mesh_color_points,
    mesh_color_resolution,
    render_mesh,
    vertex_normals,
)
from tests.render.helpers import icosphere, spot

LINEAR_MAP = torch.tensor([[0.3, -0.2, 0.5], [0.1, 0.4, -0.3], [-0.25, 0.15, 0.2]])
LINEAR_BIAS = torch.tensor([0.5, 0.4, 0.6])


def linear_field(points):
    return points @ LINEAR_MAP.T.to(points) + LINEAR_BIAS.to(points)


def _interior(mask):
    """Covered pixels whose four neighbours are covered too (untouched by antialiasing)."""
    inner = mask.clone()
    inner[:, 1:] &= mask[:, :-1]
    inner[:, :-1] &= mask[:, 1:]
    inner[:, :, 1:] &= mask[:, :, :-1]
    inner[:, :, :-1] &= mask[:, :, 1:]
    inner[:, 0] = inner[:, -1] = False
    inner[:, :, 0] = inner[:, :, -1] = False
    return inner


def test_mesh_color_lattice_layout_and_linear_exactness():
    verts = torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 2.0, 0.0], [1.0, 2.0, 1.0]])
    faces = torch.tensor([[0, 1, 2], [1, 3, 2]])
    res = torch.tensor([3, 5])
    points, offsets = mesh_color_points(verts, faces, res)
    assert points.shape[0] == 10 + 21 and offsets.tolist() == [0, 10]
    # Lattice point (i, j) = (i/R, j/R) barycentrics of corners 0, 1.
    i, j = 2, 1
    expected = (i / 5) * verts[1] + (j / 5) * verts[3] + (1 - (i + j) / 5) * verts[2]
    torch.testing.assert_close(points[10 + i * 6 - i * (i - 1) // 2 + j], expected)
    gen = torch.Generator().manual_seed(0)
    uv = torch.rand(400, 2, generator=gen)
    uv = torch.where(uv.sum(-1, keepdim=True) > 1, 1 - uv, uv)
    uv[:3] = torch.tensor([[1.0, 0.0], [0.0, 1.0], [0.0, 0.0]])  # the corners
    face = torch.randint(0, 2, (400,), generator=gen)
    colors = linear_field(points)
    got = mesh_color_lookup(colors, offsets[face], res[face], uv)
    corners = verts[faces[face]]
    at = uv[:, :1] * corners[:, 0] + uv[:, 1:] * corners[:, 1] + (1 - uv.sum(-1, keepdim=True)) * corners[:, 2]
    torch.testing.assert_close(got, linear_field(at), atol=1e-5, rtol=0)


def test_mesh_color_lookup_is_piecewise_not_face_linear():
    # A field that is not linear is resolved finer than the face: the value at a lattice
    # point inside the face is reproduced, which face-level interpolation cannot do.
    verts = torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    faces = torch.tensor([[0, 1, 2]])
    res = torch.tensor([4])
    points, offsets = mesh_color_points(verts, faces, res)
    colors = (points[:, :1] * points[:, 1:2]) * 16.0
    uv = torch.tensor([[0.25, 0.5]])  # lattice point (1, 2)
    got = mesh_color_lookup(colors, offsets, res, uv)
    torch.testing.assert_close(got, torch.tensor([[16.0 * 0.5 * 0.25]]))


def test_mesh_color_resolution_follows_area():
    verts = torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.1, 0.0, 0.0], [0.0, 0.1, 0.0]])
    faces = torch.tensor([[0, 1, 2], [0, 3, 4]])
    res = mesh_color_resolution(verts, faces, texel_size=0.1, max_subdivision=64)
    assert res[0] == math.ceil(math.sqrt(0.5 / (math.sqrt(3) / 4 * 0.01)))
    assert res[1] == 2
    assert mesh_color_resolution(verts, faces, texel_size=0.01, max_subdivision=8)[0] == 8


@pytest.mark.parametrize("mesh_fn", [icosphere, spot], ids=["icosphere", "spot"])
def test_render_linear_field_is_exact_and_outputs_are_consistent(mesh_fn):
    verts, faces = mesh_fn()
    cams = orbit_cameras(torch.tensor([0.3, -0.1]), torch.tensor([0.5, 2.4]), 2.3, math.radians(50))
    size = 64
    # texel 0.05 gives R = 4 on every icosphere face and R = 1 or 2 on Spot faces.
    settings = MeshColors(texel_size=0.05)
    out = render_mesh(verts, faces, cams, size, color_fn=linear_field, mesh_colors=settings, background=0.25)
    assert out["rgb"].shape == (2, size, size, 3) and out["opacity"].shape == (2, size, size, 1)
    assert out["face_id"].dtype == torch.int64
    mask = out["face_id"] >= 0
    inner = _interior(mask)
    if mesh_fn is icosphere:  # convex: antialiasing only touches outline pixels
        torch.testing.assert_close(out["rgb"][inner], linear_field(out["hit_points"][inner]), atol=2e-5, rtol=0)
    assert torch.all(out["rgb"][~mask & (out["opacity"][..., 0] == 0)] == 0.25)
    # Hit points lie on the camera rays at the reported depth, row 0 = top.
    origins, dirs = cams.rays(size, size)
    along = origins + out["depth"][..., None] * dirs
    torch.testing.assert_close(along[mask], out["hit_points"][mask], atol=1e-4, rtol=0)
    torch.testing.assert_close(out["normal"][mask].norm(dim=-1), torch.ones(int(mask.sum())))
    assert torch.all(out["normal"][~mask] == 0) and torch.all(out["depth"][~mask] == 0)
    # Shading normals face the camera on visible surface.
    facing = (out["normal"] * dirs).sum(-1)
    assert (facing[mask] < 0).float().mean() > 0.95


def test_render_spot_linear_field_exact_away_from_silhouettes():
    verts, faces = spot()
    cams = orbit_cameras(0.3, 0.5, 2.3, math.radians(50))
    out = render_mesh(verts, faces, cams, 64, color_fn=linear_field, mesh_colors=MeshColors(texel_size=0.05))
    inner = _interior(out["face_id"] >= 0)
    err = (out["rgb"][inner] - linear_field(out["hit_points"][inner])).abs().amax(-1)
    # Pixels next to interior contours (ears, legs, folds) are blended with their
    # neighbour across the contour; everywhere else the field is exact.
    assert (err < 2e-5).float().mean() > 0.9
    assert err.max() < 0.05


def _screen_plane(size, cams):
    """A plane at the origin, facing the camera, exactly filling the view; uv = screen."""
    half = cams.distance[0] * torch.tan(cams.fov_y[0] / 2)
    corners = torch.tensor([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])
    verts = torch.cat([corners * half, torch.zeros(4, 1)], -1)
    faces = torch.tensor([[0, 1, 2], [0, 2, 3]])
    uv = ((corners + 1) / 2)[faces]
    return verts, faces, uv


def test_texture_on_frozen_faces_reproduces_texels():
    size = 16
    cams = orbit_cameras(0.0, 0.0, 2.0, math.radians(40))
    verts, faces, uv = _screen_plane(size, cams)
    image = torch.rand(size, size, 3, generator=torch.Generator().manual_seed(2))
    frozen = MeshTexture(uv=uv, image=image, faces=torch.tensor([True, True]))
    out = render_mesh(verts, faces, cams, size, texture=frozen, color_fn=linear_field)
    assert bool((out["face_id"] >= 0).all())
    torch.testing.assert_close(out["rgb"][0], image, atol=1e-5, rtol=0)


def test_texture_and_field_share_a_mesh():
    size = 16
    cams = orbit_cameras(0.0, 0.0, 2.0, math.radians(40))
    verts, faces, uv = _screen_plane(size, cams)
    image = torch.rand(size, size, 3)
    frozen = MeshTexture(uv=uv, image=image, faces=torch.tensor([True, False]))
    out = render_mesh(verts, faces, cams, size, texture=frozen, color_fn=linear_field,
                      mesh_colors=MeshColors(texel_size=0.1))
    textured = out["face_id"][0] == 0
    field = out["face_id"][0] == 1
    assert bool(textured.any()) and bool(field.any())
    torch.testing.assert_close(out["rgb"][0][textured], image[textured], atol=1e-5, rtol=0)
    torch.testing.assert_close(out["rgb"][0][field], linear_field(out["hit_points"][0][field]), atol=1e-5, rtol=0)


def test_render_gradients_reach_vertices_and_field():
    verts, faces = icosphere(2)
    verts = verts.clone().requires_grad_(True)
    weight = torch.ones(3, requires_grad=True)
    cams = orbit_cameras(0.2, 0.4, 2.5, 0.9)
    out = render_mesh(verts, faces, cams, 32, color_fn=lambda p: torch.sigmoid(p) * weight, smooth_normals=False)
    (opacity_grad,) = torch.autograd.grad(out["opacity"].sum(), verts, retain_graph=True)
    assert opacity_grad.abs().sum() > 0  # silhouette gradients through antialiasing
    (out["rgb"].sum() + out["normal"].sum()).backward()
    assert verts.grad.abs().sum() > 0 and weight.grad.abs().sum() > 0
    assert torch.isfinite(verts.grad).all()


def test_vertex_normals_of_sphere_are_radial():
    verts, faces = icosphere(3)
    normals = vertex_normals(verts, faces)
    torch.testing.assert_close(normals, verts / verts.norm(dim=-1, keepdim=True), atol=2e-2, rtol=0)


@pytest.mark.cuda
def test_render_mesh_on_cuda_matches_cpu():
    verts, faces = icosphere(2)
    cams = orbit_cameras(0.2, 0.4, 2.5, 0.9)
    cpu = render_mesh(verts, faces, cams, 32, color_fn=linear_field, backend="torch")
    gpu = render_mesh(verts.cuda(), faces.cuda(), cams.to("cuda"), 32, color_fn=linear_field)
    agree = (cpu["face_id"] == gpu["face_id"].cpu()).float().mean()
    assert agree > 0.999
    torch.testing.assert_close(cpu["opacity"], gpu["opacity"].cpu(), atol=0.05, rtol=0)
