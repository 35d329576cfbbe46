"""Face scores: curved SDFs score, flat ones do not, and only projected points count."""

import torch

from magicclay.mesh.roar import RoarConfig, face_scores, project_to_zero_set, subgrid
from tests.mesh.helpers import grid_mesh, icosphere, plane_value, sphere_value, with_grad


def test_subgrid_covers_triangle_with_oriented_subtriangles():
    for resolution in (1, 2, 3, 5):
        weights, tris = subgrid(resolution, torch.device("cpu"), torch.float64)
        assert weights.shape == ((resolution + 1) * (resolution + 2) // 2, 3)
        assert tris.shape == (resolution**2, 3)
        assert torch.allclose(weights.sum(dim=1), torch.ones(weights.shape[0], dtype=torch.float64))
        corners = torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]], dtype=torch.float64)
        points = weights @ corners
        cross = torch.linalg.cross(points[tris[:, 1]] - points[tris[:, 0]], points[tris[:, 2]] - points[tris[:, 0]])
        assert torch.allclose(cross[:, 2], torch.full((resolution**2,), 1.0 / resolution**2, dtype=torch.float64))


def test_projection_lands_on_sphere():
    points = torch.randn(100, 3, dtype=torch.float64) * 0.3 + torch.tensor([1.2, 0.0, 0.0], dtype=torch.float64)
    projected, sdf = project_to_zero_set(points, with_grad(sphere_value()), steps=3)
    assert sdf.abs().max() < 1e-9
    assert torch.allclose(projected.norm(dim=1), torch.ones(100, dtype=torch.float64))


def test_curved_sdf_scores_and_plane_does_not():
    sphere = icosphere(2)
    scores, projected = face_scores(sphere.vertices, sphere.faces, with_grad(sphere_value(radius=1.05)), RoarConfig())
    assert projected.min() == 1.0
    assert scores.min() > 1e-3
    plane = grid_mesh(5)
    plane.vertices[:, 2] += 0.05 * torch.rand(plane.num_vertices)
    flat_scores, flat_projected = face_scores(plane.vertices, plane.faces, with_grad(plane_value()), RoarConfig())
    assert flat_projected.min() == 1.0
    assert flat_scores.abs().max() < 1e-6


def test_finer_faces_score_lower_on_the_same_sphere():
    sdf = with_grad(sphere_value())
    coarse = icosphere(1)
    fine = icosphere(3)
    coarse_scores, _ = face_scores(coarse.vertices, coarse.faces, sdf, RoarConfig())
    fine_scores, _ = face_scores(fine.vertices, fine.faces, sdf, RoarConfig())
    assert fine_scores.mean() < coarse_scores.mean() / 4


def test_only_successfully_projected_points_are_scored():
    """Regression for the authors' inverted mask: half of the sphere refuses to project
    (the SDF says NaN there); the other half must still score like a sphere, and faces
    whose points all failed must score exactly 0."""
    sphere_fn = sphere_value()

    def value(p):
        return torch.where(p[:, 2] > 0, sphere_fn(p), torch.full_like(p[:, 0], float("nan")))

    mesh = icosphere(2)
    scores, projected = face_scores(mesh.vertices, mesh.faces, with_grad(value), RoarConfig())
    z = mesh.vertices[mesh.faces][:, :, 2]
    upper, lower = (z > 0.05).all(dim=1), (z < -0.05).all(dim=1)
    assert (projected[upper] == 1).all() and (projected[lower] == 0).all()
    reference, _ = face_scores(mesh.vertices, mesh.faces, with_grad(sphere_fn), RoarConfig())
    assert torch.allclose(scores[upper], reference[upper])
    assert scores[upper].min() > 1e-3
    assert (scores[lower] == 0).all()


def test_shared_points_coincide_across_faces():
    """Every global sub-point id names one position, whatever face computes it."""
    from magicclay.mesh.adjacency import build_adjacency
    from magicclay.mesh.roar import shared_point_ids

    mesh = icosphere(1, dtype=torch.float64)
    adj = build_adjacency(mesh.faces, mesh.num_vertices)
    for resolution in (1, 2, 3, 4):
        weights, _ = subgrid(resolution, torch.device("cpu"), torch.float64)
        ids, count = shared_point_ids(mesh.faces, adj, mesh.num_vertices, resolution)
        positions = torch.einsum("pk,fkc->fpc", weights, mesh.vertices[mesh.faces]).reshape(-1, 3)
        reference = torch.zeros(count, 3, dtype=torch.float64).index_copy(0, ids.reshape(-1), positions)
        assert torch.allclose(reference[ids.reshape(-1)], positions)
        expected = mesh.num_vertices + adj.num_edges * (resolution - 1) + mesh.num_faces * (resolution - 1) * (resolution - 2) // 2
        assert count == expected and torch.unique(ids).numel() == count
