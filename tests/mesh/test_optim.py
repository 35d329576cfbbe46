import torch

from magicclay.mesh.adjacency import build_adjacency
from magicclay.mesh.geometry import vertex_edge_length
from magicclay.mesh.optim import FIRST_MOMENT, SECOND_MOMENT, MeshAdamConfig, adam_step, init_state, strip_state
from magicclay.mesh.roar import RoarConfig, roar_round
from tests.mesh.helpers import icosphere, sphere_value, with_grad


def reference_adam(grads, lr_scale, betas, eps):
    """Textbook Adam with a per-vertex scalar second moment, in float64, one vertex."""
    m = torch.zeros(3, dtype=torch.float64)
    v = torch.zeros((), dtype=torch.float64)
    position = torch.zeros(3, dtype=torch.float64)
    for t, g in enumerate(grads, start=1):
        m = betas[0] * m + (1 - betas[0]) * g
        v = betas[1] * v + (1 - betas[1]) * g.square().mean()
        position = position - lr_scale * (m / (1 - betas[0] ** t)) / ((v / (1 - betas[1] ** t)).sqrt() + eps)
    return position


def test_adam_step_matches_reference_and_scales_with_edge_length():
    mesh = icosphere(1, dtype=torch.float64)
    config = MeshAdamConfig()
    grads = [torch.randn(mesh.num_vertices, 3, dtype=torch.float64) for _ in range(4)]
    # A fixed mesh shape keeps edge lengths fixed, so compare displacements on a copy that
    # never moves: apply the steps, then undo position changes to read the pure update.
    edges = build_adjacency(mesh.faces, mesh.num_vertices).edges
    scale = config.lr * vertex_edge_length(mesh.vertices, edges)
    state = mesh
    total = torch.zeros_like(mesh.vertices)
    for t, g in enumerate(grads, start=1):
        stepped = adam_step(state, g, t, config)
        total += stepped.vertices - state.vertices
        state = stepped.with_vertices(mesh.vertices)
    for vertex in (0, 5, 11):
        expected = reference_adam([g[vertex] for g in grads], float(scale[vertex]), config.betas, config.eps)
        assert torch.allclose(total[vertex], expected)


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
