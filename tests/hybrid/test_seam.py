"""The freeze pool's seam band: full weight on kept faces, fading over the band's rings."""

from __future__ import annotations

import torch

from magicclay.hybrid.config import EditConfig, apply_overrides
from magicclay.hybrid.loop import freeze_pool, seam_weights
from magicclay.mesh.adjacency import build_adjacency
from tests.mesh.helpers import grid_mesh


def selected_square():
    """A 10 x 10 grid whose centre square of faces is selected (the rest is kept)."""
    mesh = grid_mesh(10, dtype=torch.float64)
    centre = mesh.vertices[mesh.faces].mean(dim=1)[:, :2]
    selected = ((centre - 0.5).abs() < 0.35).all(dim=1)
    mesh.frozen = torch.zeros(mesh.num_vertices, dtype=torch.bool)
    mesh.frozen[mesh.faces[~selected].reshape(-1)] = True
    return mesh, selected


def test_weights_fade_over_the_band():
    mesh, selected = selected_square()
    weights = seam_weights(mesh, build_adjacency(mesh.faces, mesh.num_vertices).edges, 2)
    assert (weights[mesh.fully_frozen_faces()] == 1).all()
    assert set(weights[~mesh.fully_frozen_faces()].double().mul(3).round().tolist()) == {2.0, 1.0, 0.0}
    deep = selected & ((mesh.vertices[mesh.faces].mean(dim=1)[:, :2] - 0.5).abs() < 0.1).all(dim=1)
    assert (weights[deep] == 0).all(), "the middle of the selection is free"
    none = seam_weights(mesh, build_adjacency(mesh.faces, mesh.num_vertices).edges, 0)
    assert torch.equal(none > 0, mesh.fully_frozen_faces()), "0 rings is the paper's hard border"


def test_pool_lies_on_the_input_with_its_weights():
    mesh, _ = selected_square()
    config = apply_overrides(EditConfig(), {"loss": {"freeze_samples": 2000}})
    points, weights = freeze_pool(mesh, config)
    assert len(points) == 2 * 2000 == len(weights)
    assert torch.allclose(points[:, 2], torch.zeros(len(points), dtype=points.dtype)), "on the input surface"
    assert set(weights.double().mul(3).round().unique().tolist()) <= {3.0, 2.0, 1.0}
    assert (weights == 1).any() and (weights < 1).any()
