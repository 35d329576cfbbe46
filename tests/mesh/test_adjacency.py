import numpy as np
import pytest
import torch
import trimesh

from magicclay.mesh.adjacency import build_adjacency, uniform_laplacian
from magicclay.mesh.geometry import sliver_ratio, vertex_normals
from magicclay.mesh.surface import frozen_from_selection
from tests.mesh.helpers import grid_mesh, icosphere


def test_edges_match_trimesh_on_closed_mesh():
    mesh = icosphere(2)
    adj = build_adjacency(mesh.faces, mesh.num_vertices)
    tm = trimesh.Trimesh(mesh.vertices.numpy(), mesh.faces.numpy(), process=False)
    expected = np.unique(np.sort(tm.edges_unique, axis=1), axis=0)
    assert np.array_equal(adj.edges.numpy(), expected)
    assert not adj.boundary_edge.any() and not adj.boundary_vertex.any()
    assert (adj.edge_faces >= 0).all()
    assert torch.equal(adj.valence, torch.bincount(torch.tensor(tm.edges_unique).reshape(-1)))


def test_face_edges_and_corners_are_consistent():
    mesh = icosphere(1)
    adj = build_adjacency(mesh.faces, mesh.num_vertices)
    for k in range(3):
        ends = torch.stack((mesh.faces[:, k], mesh.faces[:, (k + 1) % 3]), dim=1).sort(dim=1).values
        assert torch.equal(adj.edges[adj.face_edges[:, k]], ends)
    for side in range(2):
        faces, corners = adj.edge_faces[:, side], adj.edge_corner[:, side]
        assert torch.equal(adj.face_edges[faces, corners], torch.arange(adj.num_edges))
    opposite = adj.opposite_vertices(mesh.faces)
    assert not (opposite[:, :, None] == adj.edges[:, None, :]).any()
    assert (opposite[:, 0] != opposite[:, 1]).all()


def test_boundary_of_open_grid():
    n = 4
    mesh = grid_mesh(n)
    adj = build_adjacency(mesh.faces, mesh.num_vertices)
    assert int(adj.boundary_edge.sum()) == 4 * n
    xy = mesh.vertices[:, :2]
    on_rim = ((xy == 0) | (xy == 1)).any(dim=1)
    assert torch.equal(adj.boundary_vertex, on_rim)
    assert (adj.edge_faces[adj.boundary_edge, 1] == -1).all()
    assert (adj.edge_corner[adj.boundary_edge, 1] == -1).all()


def test_non_manifold_edge_is_rejected():
    faces = torch.tensor([[0, 1, 2], [1, 0, 3], [0, 1, 4]])
    with pytest.raises(ValueError):
        build_adjacency(faces, 5)


def test_uniform_laplacian_matches_dense_oracle():
    mesh = icosphere(1)
    adj = build_adjacency(mesh.faces, mesh.num_vertices)
    v = mesh.vertices.double()
    adjacency = torch.zeros(mesh.num_vertices, mesh.num_vertices, dtype=torch.float64)
    adjacency[adj.edges[:, 0], adj.edges[:, 1]] = 1
    adjacency[adj.edges[:, 1], adj.edges[:, 0]] = 1
    expected = adjacency @ v / adjacency.sum(dim=1, keepdim=True) - v
    assert torch.allclose(uniform_laplacian(v, adj.edges), expected)
    grid = grid_mesh(3).vertices.double()
    flat_adj = build_adjacency(grid_mesh(3).faces, grid.shape[0])
    assert torch.allclose(uniform_laplacian(grid, flat_adj.edges)[:, 2], torch.zeros(grid.shape[0], dtype=torch.float64))


def test_uniform_laplacian_gradcheck():
    mesh = icosphere(0)
    adj = build_adjacency(mesh.faces, mesh.num_vertices)
    v = mesh.vertices.double().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda x: uniform_laplacian(x, adj.edges), (v,))


def test_vertex_normals_point_outward_on_sphere():
    mesh = icosphere(2)
    normals = vertex_normals(mesh.vertices, mesh.faces)
    assert ((normals * mesh.vertices).sum(dim=1) > 0.99).all()


def test_sliver_ratio_is_one_for_equilateral_and_grows():
    p0 = torch.tensor([0.0, 0.0, 0.0])
    p1 = torch.tensor([1.0, 0.0, 0.0])
    assert torch.isclose(sliver_ratio(p0, p1, torch.tensor([0.5, 3**0.5 / 2, 0.0])), torch.tensor(1.0))
    assert sliver_ratio(p0, p1, torch.tensor([0.5, 0.05, 0.0])) > 5
    assert torch.isinf(sliver_ratio(p0, p1, torch.tensor([2.0, 0.0, 0.0])))


def test_frozen_from_selection_freezes_every_vertex_of_unselected_faces():
    mesh = grid_mesh(3)
    selected = torch.rand(mesh.num_faces) < 0.5
    frozen = frozen_from_selection(mesh.faces, selected, mesh.num_vertices)
    assert frozen[mesh.faces[~selected]].all()
    touches_unselected = torch.zeros(mesh.num_vertices, dtype=torch.bool)
    for face in mesh.faces[~selected].tolist():
        touches_unselected[face] = True
    assert torch.equal(frozen, touches_unselected)


@pytest.mark.cuda
def test_adjacency_on_cuda_matches_cpu():
    mesh = icosphere(2)
    cpu = build_adjacency(mesh.faces, mesh.num_vertices)
    gpu = build_adjacency(mesh.faces.cuda(), mesh.num_vertices)
    assert torch.equal(cpu.edges, gpu.edges.cpu()) and torch.equal(cpu.edge_faces, gpu.edge_faces.cpu())
