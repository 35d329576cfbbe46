"""Winding numbers and distances against analytic values and trimesh's brute force."""

import math

import numpy as np
import pytest
import torch
import trimesh

from magicclay.field.winding import cluster_faces, signed_distance, unsigned_distance, winding_number
from tests.conftest import shared_data

RADIUS = 1.0
# An icosphere's faces lie inside the sphere by at most this much at subdivision 3.
INSCRIBED = 0.98


def _mesh_tensors(mesh):
    return torch.tensor(mesh.vertices, dtype=torch.float32), torch.tensor(mesh.faces, dtype=torch.int64)


def _points_in_shell(count, low, high, seed=0):
    generator = torch.Generator().manual_seed(seed)
    direction = torch.nn.functional.normalize(torch.randn(count, 3, generator=generator), dim=-1)
    return direction * (low + (high - low) * torch.rand(count, 1, generator=generator))


@pytest.fixture(scope="module")
def sphere():
    return _mesh_tensors(trimesh.creation.icosphere(subdivisions=3, radius=RADIUS))


@pytest.mark.parametrize("beta", [math.inf, 3.0])
def test_closed_mesh_winding_is_one_inside_zero_outside(sphere, beta):
    inside = _points_in_shell(150, 0.0, INSCRIBED * 0.95)
    outside = _points_in_shell(150, 1.05, 3.0)
    tolerance = 1e-4 if beta == math.inf else 2e-2
    torch.testing.assert_close(winding_number(inside, *sphere, beta=beta), torch.ones(150), atol=tolerance, rtol=0)
    torch.testing.assert_close(winding_number(outside, *sphere, beta=beta), torch.zeros(150), atol=tolerance, rtol=0)


def test_open_mesh_winding_is_half_at_hole():
    mesh = trimesh.creation.icosphere(subdivisions=3, radius=RADIUS)
    cap = mesh.triangles_center[:, 2] > 0.8
    mesh.update_faces(~cap)
    vertices, faces = _mesh_tensors(mesh)
    # Boundary edges occur in one face only; their mean height is the height of the hole's rim.
    edges, counts = np.unique(mesh.edges_sorted, axis=0, return_counts=True)
    rim_height = mesh.vertices[edges[counts == 1].ravel(), 2].mean()
    centre_of_hole = torch.tensor([[0.0, 0.0, rim_height]], dtype=torch.float32)
    assert abs(winding_number(centre_of_hole, vertices, faces).item() - 0.5) < 0.03
    assert winding_number(torch.zeros(1, 3), vertices, faces).item() > 0.9
    assert winding_number(torch.tensor([[0.0, 0.0, -2.0]]), vertices, faces).abs().item() < 0.05


def test_unsigned_distance_matches_trimesh_brute_force():
    mesh = trimesh.load(shared_data("spot", "spot_triangulated.obj"), force="mesh", process=False)
    vertices, faces = _mesh_tensors(mesh)
    generator = torch.Generator().manual_seed(1)
    low, high = vertices.amin(0) - 0.3, vertices.amax(0) + 0.3
    points = low + (high - low) * torch.rand(300, 3, generator=generator)
    _, expected, _ = trimesh.proximity.closest_point_naive(mesh, points.numpy())
    torch.testing.assert_close(unsigned_distance(points, vertices, faces), torch.tensor(expected, dtype=torch.float32),
                               atol=1e-5, rtol=0)


def test_sign_is_unchanged_by_welding_uv_seams():
    # Spot's OBJ splits vertices at UV seams; the welded mesh must give the same winding numbers.
    split = trimesh.load(shared_data("spot", "spot_triangulated.obj"), force="mesh", process=False)
    welded = split.copy()
    welded.merge_vertices(merge_tex=True, merge_norm=True)
    points = _points_in_shell(2000, 0.0, 1.2, seed=2)
    split_w = winding_number(points, *_mesh_tensors(split))
    welded_w = winding_number(points, *_mesh_tensors(welded))
    torch.testing.assert_close(split_w, welded_w, atol=1e-3, rtol=0)
    inside = torch.tensor(welded.contains(points.numpy()))
    assert ((split_w > 0.5) == inside).float().mean().item() == 1.0


def test_signed_distance_of_sphere(sphere):
    points = _points_in_shell(500, 0.0, 2.0, seed=3)
    radius = points.norm(dim=-1)
    # Polygonal sphere: the true distance is between the inscribed and the unit sphere's.
    sdf = signed_distance(points, *sphere)
    assert torch.all(sdf >= radius - RADIUS - 1e-5)
    assert torch.all(sdf <= radius - INSCRIBED * RADIUS + 1e-5)


def test_clusters_cover_every_face_once(sphere):
    vertices, faces = sphere
    clusters = cluster_faces(vertices, faces, cluster_size=7)
    assert clusters.valid.sum().item() == faces.shape[0]
    torch.testing.assert_close(clusters.area_normal.sum(0), torch.zeros(3), atol=1e-5, rtol=0)


@pytest.mark.cuda
def test_cuda_matches_cpu(sphere):
    points = _points_in_shell(200, 0.0, 2.0)
    cpu = winding_number(points, *sphere)
    cuda = winding_number(points.cuda(), *(t.cuda() for t in sphere)).cpu()
    torch.testing.assert_close(cuda, cpu, atol=1e-4, rtol=0)
