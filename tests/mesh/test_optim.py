import torch

from magicclay.mesh.adjacency import build_adjacency
from magicclay.mesh.optim import (
    FIRST_MOMENT,
    SECOND_MOMENT,
    MeshAdamConfig,
    adam_step,
    init_state,
    smoothing_system,
    strip_state,
)
from magicclay.mesh.roar import RoarConfig, roar_round
from tests.mesh.helpers import icosphere, sphere_value, with_grad


def dense_system(mesh, smoothing: float) -> torch.Tensor:
    """(I + λL) restricted to the editable vertices, dense float64, L the combinatorial Laplacian."""
    edges = build_adjacency(mesh.faces, mesh.num_vertices).edges
    laplacian = torch.zeros(mesh.num_vertices, mesh.num_vertices, dtype=torch.float64)
    laplacian[edges[:, 0], edges[:, 1]] = -1.0
    laplacian[edges[:, 1], edges[:, 0]] = -1.0
    laplacian -= torch.diag(laplacian.sum(dim=1))
    editable = torch.nonzero(~mesh.frozen).squeeze(1)
    system = torch.eye(mesh.num_vertices, dtype=torch.float64) + smoothing * laplacian
    return system[editable][:, editable]


def half_frozen_sphere():
    mesh = icosphere(2, dtype=torch.float64)
    mesh.frozen[mesh.vertices[:, 1] < -0.2] = True
    return mesh


def test_smoothing_system_solves_the_reduced_system():
    mesh = half_frozen_sphere()
    system = smoothing_system(mesh, MeshAdamConfig(smoothing=20.0))
    rhs = torch.randn(system.editable.numel(), 3, dtype=torch.float64)
    solution = system.solve(rhs)
    assert torch.allclose(dense_system(mesh, 20.0) @ solution, rhs, atol=1e-4)


def test_step_matches_the_dense_reference():
    mesh = half_frozen_sphere()
    config = MeshAdamConfig(lr=0.01, smoothing=10.0)
    dense = dense_system(mesh, config.smoothing)
    editable = ~mesh.frozen
    beta1, beta2 = config.betas
    first = torch.zeros(int(editable.sum()), 3, dtype=torch.float64)
    second = torch.zeros_like(first)
    expected = mesh.vertices.clone()
    state = mesh
    for t in range(1, 5):
        grad = torch.randn(mesh.num_vertices, 3, dtype=torch.float64)
        smooth = torch.linalg.solve(dense, grad[editable])
        first = beta1 * first + (1 - beta1) * smooth
        second = beta2 * second + (1 - beta2) * smooth.square()
        step = config.lr * (first / (1 - beta1**t)) / (second.max() / (1 - beta2**t)).sqrt()
        expected[editable] -= torch.linalg.solve(dense, step)
        state = adam_step(state, grad, t, config)
    assert torch.allclose(state.vertices, expected, atol=1e-6)


def test_frozen_vertices_get_exactly_zero_update():
    mesh = icosphere(2)
    mesh.frozen[torch.rand(mesh.num_vertices) < 0.5] = True
    state = init_state(mesh)
    before_vertices = state.vertices.clone()
    before_first = state.vertex_attrs[FIRST_MOMENT].clone()
    for t in range(1, 4):
        state = adam_step(state, torch.randn(mesh.num_vertices, 3) * 1e3, t)
    frozen = mesh.frozen
    assert torch.equal(state.vertices[frozen], before_vertices[frozen])
    assert torch.equal(state.vertex_attrs[FIRST_MOMENT][frozen], before_first[frozen])
    assert (state.vertex_attrs[SECOND_MOMENT][frozen] == 0).all()
    assert (state.vertices[~frozen] != before_vertices[~frozen]).any(dim=1).all()


def roughness(mesh, displacement: torch.Tensor) -> float:
    """Mean squared difference of the displacement across edges, over its mean square."""
    edges = build_adjacency(mesh.faces, mesh.num_vertices).edges
    jump = (displacement[edges[:, 0]] - displacement[edges[:, 1]]).square().sum(dim=1).mean()
    return float(jump / displacement.square().sum(dim=1).mean())


def test_noisy_gradients_give_smooth_bounded_steps():
    mesh = half_frozen_sphere()
    noise = torch.randn(mesh.num_vertices, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    plain = adam_step(mesh, noise, 1, MeshAdamConfig(lr=0.01, smoothing=0.0)).vertices - mesh.vertices
    smooth = adam_step(mesh, noise, 1, MeshAdamConfig(lr=0.01, smoothing=20.0)).vertices - mesh.vertices
    assert roughness(mesh, smooth) < 0.1 * roughness(mesh, plain)
    assert smooth.abs().max() <= 0.01 + 1e-9 and plain.abs().max() <= 0.01 + 1e-9


def test_state_survives_remeshing_and_strips_cleanly():
    mesh = icosphere(1)
    state = adam_step(mesh, torch.randn(mesh.num_vertices, 3), 1)
    remeshed, stats = roar_round(state, with_grad(sphere_value(radius=1.1)), RoarConfig(split_threshold=0.0, max_splits=10))
    assert stats.splits == 10
    for column in (FIRST_MOMENT, SECOND_MOMENT):
        assert remeshed.vertex_attrs[column].shape[0] == remeshed.num_vertices
    new = remeshed.vertex_attrs["source_index"] < 0
    assert (remeshed.vertex_attrs[SECOND_MOMENT][new] > 0).all(), "new vertices inherit blended moments"
    stepped = adam_step(remeshed, torch.randn(remeshed.num_vertices, 3), 2)
    assert torch.isfinite(stepped.vertices).all()
    assert set(strip_state(stepped).vertex_attrs) == {"source_index"}
