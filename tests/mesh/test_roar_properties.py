"""Property tests: any sequence of ROAR rounds on any manifold keeps every invariant."""

from __future__ import annotations

import torch
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from magicclay.mesh import SurfaceMesh
from magicclay.mesh.adjacency import build_adjacency
from magicclay.mesh.roar import RoarConfig, cleanup_flipped_faces, roar_round
from magicclay.mesh.surface import frozen_from_selection
from tests.mesh.helpers import check_manifold, euler_characteristic, grid_mesh, icosphere, sphere_value, with_grad


def drop_unused_vertices(mesh: SurfaceMesh, keep_faces: torch.Tensor) -> SurfaceMesh:
    faces = mesh.faces[keep_faces]
    used = torch.zeros(mesh.num_vertices, dtype=torch.bool)
    used[faces.reshape(-1)] = True
    compact = torch.cumsum(used, 0) - 1
    return SurfaceMesh(
        vertices=mesh.vertices[used],
        faces=compact[faces],
        frozen=mesh.frozen[used],
        vertex_attrs={"source_index": torch.arange(int(used.sum()))},
        face_attrs={"face_id": torch.arange(faces.shape[0])},
    )


def is_manifold(mesh: SurfaceMesh) -> bool:
    try:
        check_manifold(mesh)
    except AssertionError:
        return False
    return True


@st.composite
def meshes(draw) -> SurfaceMesh:
    kind = draw(st.sampled_from(["sphere", "open_sphere", "grid"]))
    generator = torch.Generator().manual_seed(draw(st.integers(0, 2**31 - 1)))
    if kind == "grid":
        mesh = grid_mesh(draw(st.integers(3, 7)))
        mesh.vertices[:, 2] += 0.1 * torch.rand(mesh.num_vertices, generator=generator)
    else:
        mesh = icosphere(draw(st.integers(1, 2)))
        if kind == "open_sphere":
            direction = torch.randn(3, generator=generator)
            height = draw(st.floats(-0.3, 0.6))
            centroids = mesh.vertices[mesh.faces].mean(dim=1)
            mesh = drop_unused_vertices(mesh, centroids @ (direction / direction.norm()) < height)
    jitter = draw(st.floats(0.0, 0.05))
    mesh.vertices += jitter * torch.randn(mesh.vertices.shape, generator=generator)
    selected = torch.rand(mesh.num_faces, generator=generator) < draw(st.floats(0.3, 1.0))
    frozen = frozen_from_selection(mesh.faces, selected, mesh.num_vertices)
    attrs = {
        "source_index": mesh.vertex_attrs["source_index"],
        "rest": mesh.vertices.clone().double(),
        "weights": torch.softmax(torch.randn(mesh.num_vertices, 4, generator=generator), dim=1),
        "selected": torch.rand(mesh.num_vertices, generator=generator) < 0.5,
    }
    face_attrs = {"face_id": mesh.face_attrs["face_id"], "material": torch.randint(0, 3, (mesh.num_faces,), generator=generator)}
    return SurfaceMesh(mesh.vertices, mesh.faces, frozen, attrs, face_attrs)


@st.composite
def sdfs(draw):
    center = draw(st.tuples(*[st.floats(-0.3, 0.3)] * 3))
    radius = draw(st.floats(0.3, 1.5))
    second = draw(st.tuples(*[st.floats(-1.0, 1.0)] * 3))
    sphere_a, sphere_b = sphere_value(center, radius), sphere_value(second, radius / 2)
    union = draw(st.booleans())
    return with_grad(lambda p: torch.minimum(sphere_a(p), sphere_b(p)) if union else sphere_a(p))


configs = st.builds(
    RoarConfig,
    subdivisions=st.integers(2, 4),
    split_threshold=st.sampled_from([0.0, 1e-3, 1e-2, 1.0]),
    collapse_threshold=st.sampled_from([0.0, 1e-2, 0.1, 1.0, 1.0]),
    collapse_max_face_score=st.sampled_from([1e-3, 2.0, 2.0]),
    max_splits=st.integers(0, 60),
    extra_faces=st.integers(0, 200),
    max_sliver_ratio=st.sampled_from([5.0, 50.0]),
    min_normal_dot=st.sampled_from([0.2, -0.5]),
    min_edge_length=st.sampled_from([0.0, 0.05, 0.2]),
    max_edge_length=st.sampled_from([float("inf"), 0.3, 0.15]),
    split_max_offset=st.sampled_from([0.0, 0.1, 0.5]),
    max_flip_dihedral_deg=st.sampled_from([20.0, 180.0]),
    split_dihedral_deg=st.sampled_from([40.0, 180.0]),
    relax_iterations=st.integers(0, 3),
    collapse_passes=st.integers(1, 3),
    split_passes=st.integers(1, 3),
    flip_passes=st.integers(0, 2),
)


def frozen_snapshot(mesh: SurfaceMesh):
    """Frozen vertices keyed by source index, and fully frozen faces as source-index triples."""
    source = mesh.vertex_attrs["source_index"]
    frozen_ids = source[mesh.frozen]
    rows = {name: column[mesh.frozen] for name, column in mesh.vertex_attrs.items()}
    order = torch.argsort(frozen_ids)
    vertices = mesh.vertices[mesh.frozen][order]
    rows = {name: column[order] for name, column in rows.items()}
    full = mesh.fully_frozen_faces()
    triples = source[mesh.faces[full]]
    # Rotate each triple so its smallest id comes first: orientation-preserving identity.
    shift = torch.argmin(triples, dim=1, keepdim=True)
    rotated = torch.gather(triples, 1, (shift + torch.arange(3)) % 3)
    face_rows = {name: column[full] for name, column in mesh.face_attrs.items()}
    face_order = torch.argsort(rotated[:, 0] * 10**6 + rotated[:, 1] * 10**3 + rotated[:, 2])
    return vertices, rows, rotated[face_order], {name: c[face_order] for name, c in face_rows.items()}


def boundary_snapshot(mesh: SurfaceMesh):
    adj = build_adjacency(mesh.faces, mesh.num_vertices)
    source = mesh.vertex_attrs["source_index"]
    edges = torch.sort(source[adj.edges[adj.boundary_edge]], dim=1).values
    order = torch.argsort(edges[:, 0] * 10**6 + edges[:, 1])
    ids = torch.sort(source[adj.boundary_vertex]).values
    positions = mesh.vertices[adj.boundary_vertex][torch.argsort(source[adj.boundary_vertex])]
    return edges[order], ids, positions


def mesh_step(mesh: SurfaceMesh, generator: torch.Generator, size: float) -> SurfaceMesh:
    """Random motion of the editable interior vertices (boundaries stay, to check ROAR keeps them)."""
    noise = size * torch.randn(mesh.vertices.shape, generator=generator)
    fixed = mesh.frozen | build_adjacency(mesh.faces, mesh.num_vertices).boundary_vertex
    return mesh.with_vertices(torch.where(fixed[:, None], mesh.vertices, mesh.vertices + noise))


@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
@given(meshes(), sdfs(), configs, st.integers(1, 3), st.floats(0.0, 0.03), st.integers(0, 2**31 - 1))
def test_rounds_keep_manifold_frozen_boundary_and_tables(mesh, sdf_fn, config, rounds, step_size, seed):
    assume(is_manifold(mesh))
    original_rest = mesh.vertex_attrs["rest"].clone()
    euler = euler_characteristic(mesh)
    frozen_before = frozen_snapshot(mesh)
    boundary_before = boundary_snapshot(mesh)
    generator = torch.Generator().manual_seed(seed)
    config = RoarConfig.for_input(mesh.num_faces, **{**config.__dict__, "max_faces": None})
    budget = config.max_faces
    for _ in range(rounds):
        mesh = mesh_step(mesh, generator, step_size)
        mesh, _ = cleanup_flipped_faces(mesh, config)
        mesh, stats = roar_round(mesh, sdf_fn, config)
        assert stats.faces_after == mesh.num_faces <= max(budget, stats.faces_before)
        check_manifold(mesh)
    assert euler_characteristic(mesh) == euler

    vertices, rows, triples, face_rows = frozen_snapshot(mesh)
    assert torch.equal(vertices, frozen_before[0])
    for name, column in rows.items():
        assert torch.equal(column, frozen_before[1][name]), name
    assert torch.equal(triples, frozen_before[2])
    for name, column in face_rows.items():
        assert torch.equal(column, frozen_before[3][name]), name

    edges, ids, positions = boundary_snapshot(mesh)
    assert torch.equal(edges, boundary_before[0]) and torch.equal(ids, boundary_before[1])
    assert torch.equal(positions, boundary_before[2])

    source = mesh.vertex_attrs["source_index"]
    survivors = source[source >= 0]
    assert survivors.unique().numel() == survivors.numel()
    assert (mesh.vertex_attrs["selected"][source < 0] == False).all()  # noqa: E712
    assert torch.isfinite(mesh.vertices).all()
    # Survivors keep their own rows; new rows are convex blends.
    assert torch.equal(mesh.vertex_attrs["rest"][source >= 0], original_rest[survivors])
    weights = mesh.vertex_attrs["weights"]
    assert torch.allclose(weights.sum(dim=1), torch.ones(mesh.num_vertices), atol=1e-5) and (weights >= 0).all()
