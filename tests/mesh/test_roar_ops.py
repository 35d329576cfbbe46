"""Single topology operations: edge splits, collapse guards, flip rules, relaxation, cleanup."""

import pytest
import torch

from magicclay.mesh import SurfaceMesh
from magicclay.mesh.adjacency import build_adjacency
from magicclay.mesh.geometry import face_areas, face_normals
from magicclay.mesh.roar import (
    RoarConfig,
    cleanup_flipped_faces,
    collapse_pass,
    faces_stay_healthy,
    flip_allowed,
    flipped_faces,
    relax_tangentially,
    roar_round,
    split_candidates,
    split_edges,
    split_positions,
    valence_flip_pass,
)
from magicclay.mesh.quality import min_corner_angles
from tests.mesh.helpers import check_manifold, grid_mesh, icosphere, plane_value, sphere_value, with_grad

NO_COLLAPSE = dict(collapse_threshold=0.0)


def face_disjoint_edges(mesh, count):
    """`count` interior edges of `mesh` no two of which share a face."""
    adj = build_adjacency(mesh.faces, mesh.num_vertices)
    used, chosen = set(), []
    for edge in range(adj.num_edges):
        faces = set(adj.edge_faces[edge].tolist())
        if -1 not in faces and not faces & used:
            chosen.append(edge)
            used |= faces
        if len(chosen) == count:
            break
    return adj, torch.tensor(chosen)


def test_edge_split_blends_vertex_rows_and_inherits_face_rows():
    mesh = icosphere(1)
    mesh.vertex_attrs["rest"] = mesh.vertices.clone()
    mesh.vertex_attrs["tag"] = torch.ones(mesh.num_vertices, dtype=torch.bool)
    adj, edge_ids = face_disjoint_edges(mesh, 3)
    midpoints = mesh.vertices[adj.edges[edge_ids]].mean(dim=1)
    split = split_edges(mesh, adj, edge_ids, midpoints)
    check_manifold(split)
    assert split.num_faces == mesh.num_faces + 6 and split.num_vertices == mesh.num_vertices + 3
    assert torch.equal(split.vertex_attrs["source_index"][-3:], torch.full((3,), -1))
    assert not split.vertex_attrs["tag"][-3:].any() and not split.frozen[-3:].any()
    assert torch.allclose(split.vertex_attrs["rest"][-3:], midpoints)
    parents = adj.edge_faces[edge_ids].reshape(-1)
    children_area = face_areas(split.vertices, split.faces)
    parent_area = face_areas(mesh.vertices, mesh.faces)
    for parent in parents.tolist():
        children = split.face_attrs["face_id"] == parent
        assert int(children.sum()) == 2
        assert torch.isclose(children_area[children].sum(), parent_area[parent])
        assert (face_normals(split.vertices, split.faces)[children] @ face_normals(mesh.vertices, mesh.faces)[parent] > 0.999).all()


def test_split_candidates_follow_scores_length_limits_and_rules():
    mesh = grid_mesh(4)
    mesh.frozen[:5] = True  # the first row of vertices: the faces of the first row are kept
    adj = build_adjacency(mesh.faces, mesh.num_vertices)
    scores = torch.ones(mesh.num_faces)
    edge_ids, _ = split_candidates(mesh, adj, scores, RoarConfig())
    assert edge_ids.numel() > 0
    assert not adj.boundary_edge[edge_ids].any(), "boundary edges never split"
    assert not mesh.fully_frozen_faces()[adj.edge_faces[edge_ids]].any(), "kept faces never change"
    floor, _ = split_candidates(mesh, adj, scores, RoarConfig(min_edge_length=1.0))
    assert floor.numel() == 0, "below the length floor a score does not split"
    long, _ = split_candidates(mesh, adj, torch.zeros(mesh.num_faces), RoarConfig(max_edge_length=0.3))
    lengths = (mesh.vertices[adj.edges[long, 0]] - mesh.vertices[adj.edges[long, 1]]).norm(dim=-1)
    assert long.numel() > 0 and (lengths > 0.3).all(), "edges above the limit split without a score"


def test_split_offset_toward_the_zero_set_is_bounded():
    mesh = icosphere(1)
    adj, edge_ids = face_disjoint_edges(mesh, 10)
    config = RoarConfig(split_max_offset=0.1, max_projection_distance=10.0, max_split_tilt_deg=90.0)
    positions = split_positions(mesh, adj, edge_ids, with_grad(sphere_value(radius=1.3)), config)
    ends = mesh.vertices[adj.edges[edge_ids]]
    offset = (positions - ends.mean(dim=1)).norm(dim=-1)
    length = (ends[:, 0] - ends[:, 1]).norm(dim=-1)
    assert (offset <= 0.1 * length + 1e-6).all() and (offset > 0.09 * length).all()
    tilted = split_positions(mesh, adj, edge_ids, with_grad(sphere_value(radius=1.3)), replace_tilt(config, 1.0))
    assert torch.allclose(tilted, ends.mean(dim=1)), "a tilting split stays at the midpoint"


def replace_tilt(config, degrees):
    from dataclasses import replace

    return replace(config, max_split_tilt_deg=degrees)


def test_splits_refine_a_curved_patch_without_folding():
    mesh = icosphere(1)
    config = RoarConfig(split_threshold=0.0, flip_passes=0, relax_iterations=0, **NO_COLLAPSE)
    out, stats = roar_round(mesh, with_grad(sphere_value(radius=1.0)), config)
    check_manifold(out)
    assert stats.splits > 0 and out.num_faces == mesh.num_faces + 2 * stats.splits
    adj = build_adjacency(out.faces, out.num_vertices)
    normals = face_normals(out.vertices, out.faces)
    cosine = (normals[adj.edge_faces[:, 0]] * normals[adj.edge_faces[:, 1]]).sum(dim=-1)
    assert (cosine > 0.5).all(), "no edge folds"


def test_a_held_round_leaves_held_vertices_and_their_faces_alone_and_restores_frozen():
    mesh = icosphere(1)
    mesh.frozen[0] = True
    held = mesh.vertices[:, 2] > 0.0
    held[0] = False
    config = RoarConfig(split_threshold=0.0, relax_iterations=1, **NO_COLLAPSE)
    out, stats = roar_round(mesh, with_grad(sphere_value(radius=1.0)), config, hold=held)
    check_manifold(out)
    assert stats.splits > 0, "the round still works on the rest"
    assert "_roar_frozen" not in out.vertex_attrs
    source = out.vertex_attrs["source_index"]
    kept = source >= 0
    assert torch.equal(out.frozen[kept], mesh.frozen[source[kept]]), "frozen as before, held ones editable again"
    assert not out.frozen[~kept].any()
    survivors = kept & held[source.clamp(min=0)]
    assert torch.equal(out.vertices[survivors], mesh.vertices[source[survivors]]), "held vertices never move"
    held_faces = held[mesh.faces].all(dim=1)
    out_faces = {tuple(sorted(source[f].tolist())) for f in out.faces if (source[f] >= 0).all()}
    assert all(tuple(sorted(f.tolist())) in out_faces for f in mesh.faces[held_faces]), "held faces are untouched"


def test_tetrahedron_never_collapses():
    tetra = SurfaceMesh(
        vertices=torch.tensor([[1.0, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]]),
        faces=torch.tensor([[0, 1, 2], [0, 3, 1], [0, 2, 3], [1, 3, 2]]),
        frozen=torch.zeros(4, dtype=torch.bool),
    )
    config = RoarConfig(split_threshold=1.0, split_dihedral_deg=180.0, collapse_threshold=10.0, collapse_max_face_score=10.0)
    out, stats = roar_round(tetra, with_grad(sphere_value(radius=1.7)), config)
    assert stats.collapses == 0 and torch.equal(out.faces, tetra.faces)


def test_flat_region_collapses_and_stays_manifold():
    mesh = grid_mesh(8)
    config = RoarConfig(split_threshold=1.0, collapse_threshold=0.01, collapse_max_face_score=0.01)
    out, stats = roar_round(mesh, with_grad(plane_value()), config)
    check_manifold(out)
    assert stats.collapses > 0 and out.num_faces == mesh.num_faces - 2 * stats.collapses


def single_candidate(mesh, removed, kept):
    adj = build_adjacency(mesh.faces, mesh.num_vertices)
    edge = adj.edges.tolist().index(sorted([removed, kept]))
    return adj, torch.tensor([edge]), torch.tensor([removed]), torch.tensor([kept]), torch.zeros(1)


def test_collapse_onto_frozen_vertex_keeps_it_and_its_rows():
    mesh = grid_mesh(4)
    mesh.vertex_attrs["rest"] = mesh.vertices.clone()
    frozen_vertex, editable = 6, 7
    mesh.frozen[frozen_vertex] = True
    out, _, keep, done = collapse_pass(mesh, *single_candidate(mesh, editable, frozen_vertex), RoarConfig())
    assert done == 1
    check_manifold(out)
    survivor = int(torch.nonzero(out.vertex_attrs["source_index"] == frozen_vertex))
    assert out.frozen[survivor] and torch.equal(out.vertices[survivor], mesh.vertices[frozen_vertex])
    assert torch.equal(out.vertex_attrs["rest"][survivor], mesh.vertex_attrs["rest"][frozen_vertex])
    assert not keep[editable]


def test_collapse_that_would_create_a_fully_frozen_face_is_vetoed():
    mesh = grid_mesh(4)
    ring = [1, 2, 3, 6, 8, 11, 12, 13]
    mesh.frozen[ring] = True
    out, _, _, done = collapse_pass(mesh, *single_candidate(mesh, 7, 6), RoarConfig())
    assert done == 0 and torch.equal(out.faces, mesh.faces)


def test_collapse_that_folds_a_face_is_vetoed():
    mesh = grid_mesh(4)
    # Pull vertex 7 far past its neighbour 12 so that collapsing 12 onto 7 would fold faces.
    mesh.vertices[7] = torch.tensor([0.9, 0.9, 0.0])
    mesh.vertices[6] = torch.tensor([0.3, 0.75, 0.0])
    out, _, _, done = collapse_pass(mesh, *single_candidate(mesh, 6, 7), RoarConfig())
    assert done == 0


def test_sliver_guard():
    vertices = torch.tensor([[0.0, 0, 0], [1, 0, 0], [0.5, 0.8, 0], [0.5, 0.02, 0]])
    old = torch.tensor([[0, 1, 2]])
    sliver = torch.tensor([[0, 1, 3]])
    config = RoarConfig()
    assert faces_stay_healthy(vertices, old, old, config).all()
    assert not faces_stay_healthy(vertices, old, sliver, config).any()
    assert faces_stay_healthy(vertices, sliver, sliver, config).all(), "an existing sliver may stay as it is"


def quad(frozen: list[int]) -> tuple[SurfaceMesh, torch.Tensor]:
    """Two triangles (a, b, c), (b, a, d) around the diagonal a=0, b=1; c=2, d=3, plus a
    surrounding ring so that the diagonal and its quad are interior."""
    mesh = grid_mesh(3)
    adj = build_adjacency(mesh.faces, mesh.num_vertices)
    interior = torch.nonzero(~adj.boundary_edge & ~adj.boundary_vertex[adj.edges].any(dim=1)).squeeze(1)
    edge = interior[:1]
    a, b = adj.edges[edge[0]].tolist()
    c, d = adj.opposite_vertices(mesh.faces)[edge[0]].tolist()
    names = [a, b, c, d]
    mesh.frozen[[names[i] for i in frozen]] = True
    return mesh, edge


def test_flip_frozen_rules():
    config = RoarConfig()
    cases = {
        (): True,
        (0,): True,  # an opposite vertex is editable
        (0, 1): True,  # endpoints frozen, opposites editable
        (2, 3): True,  # endpoints editable
        (0, 2, 3): False,  # one endpoint and both opposites frozen
        (0, 1, 2): False,  # face (a, b, c) is fully frozen
        (0, 1, 2, 3): False,
    }
    for frozen, expected in cases.items():
        mesh, edge = quad(list(frozen))
        adj = build_adjacency(mesh.faces, mesh.num_vertices)
        assert bool(flip_allowed(mesh, adj, edge, config)) == expected, frozen


def test_boundary_edges_never_flip():
    mesh = grid_mesh(3)
    adj = build_adjacency(mesh.faces, mesh.num_vertices)
    boundary = torch.nonzero(adj.boundary_edge).squeeze(1)
    assert not flip_allowed(mesh, adj, boundary, RoarConfig()).any()


def union_jack(n: int) -> SurfaceMesh:
    """Grid whose diagonals alternate per cell: interior valences alternate between 8 and 4."""
    mesh = grid_mesh(n)
    faces = mesh.faces.clone()
    cells = n * n
    i = torch.arange(cells) // n
    j = torch.arange(cells) % n
    swap = (i + j) % 2 == 1
    v00 = i * (n + 1) + j
    v10, v01, v11 = v00 + n + 1, v00 + 1, v00 + n + 2
    faces[:cells] = torch.where(swap[:, None], torch.stack((v00, v10, v01), 1), faces[:cells])
    faces[cells:] = torch.where(swap[:, None], torch.stack((v10, v11, v01), 1), faces[cells:])
    return SurfaceMesh(mesh.vertices, faces, mesh.frozen, mesh.vertex_attrs, mesh.face_attrs)


def valence_energy(mesh: SurfaceMesh) -> int:
    adj = build_adjacency(mesh.faces, mesh.num_vertices)
    target = torch.where(adj.boundary_vertex, 4, 6)
    return int((adj.valence - target).square().sum())


def test_flip_across_a_crease_is_refused():
    mesh, edge = quad([])
    assert flip_allowed(mesh, build_adjacency(mesh.faces, mesh.num_vertices), edge, RoarConfig())
    adj = build_adjacency(mesh.faces, mesh.num_vertices)
    c = adj.opposite_vertices(mesh.faces)[edge, 0]
    mesh.vertices[c, 2] = 0.6  # lift one side: the pair now meets at a crease
    assert not flip_allowed(mesh, build_adjacency(mesh.faces, mesh.num_vertices), edge, RoarConfig())


def test_relaxation_evens_out_triangles_in_their_plane_and_keeps_frozen():
    mesh = grid_mesh(6)
    generator = torch.Generator().manual_seed(0)
    adj = build_adjacency(mesh.faces, mesh.num_vertices)
    mesh.frozen[:3] = True
    inner = ~adj.boundary_vertex
    # At most 0.04 per axis on a 1/6 grid: no vertex can cross the opposite edge of a face.
    jitter = 0.08 * (torch.rand(mesh.num_vertices, 2, generator=generator) - 0.5)
    mesh.vertices[inner, :2] += jitter[inner]
    assert (face_normals(mesh.vertices, mesh.faces)[:, 2] > 0).all(), "jittered, not folded"
    before = min_corner_angles(mesh.vertices, mesh.faces)
    relaxed = relax_tangentially(mesh, RoarConfig(relax_iterations=5))
    after = min_corner_angles(relaxed.vertices, relaxed.faces)
    assert after.min() > before.min() and after.mean() > before.mean()
    assert torch.equal(relaxed.vertices[:, 2], mesh.vertices[:, 2]), "vertices stay in the tangent plane"
    fixed = mesh.frozen | adj.boundary_vertex
    assert torch.equal(relaxed.vertices[fixed], mesh.vertices[fixed])


def test_valence_flips_lower_the_valence_energy():
    mesh = union_jack(6)
    check_manifold(mesh)
    energies = [valence_energy(mesh)]
    for _ in range(3):
        mesh, flips = valence_flip_pass(mesh, RoarConfig())
        check_manifold(mesh)
        energies.append(valence_energy(mesh))
    assert all(later <= earlier for earlier, later in zip(energies, energies[1:]))
    assert energies[-1] < energies[0]


def test_cleanup_removes_faces_folded_by_a_bad_step():
    mesh = icosphere(2)
    before = mesh.num_faces
    adj = build_adjacency(mesh.faces, mesh.num_vertices)
    # Drag vertex 0 in its tangent plane past the far edge of one of its faces: that fan folds.
    face = int(torch.nonzero((mesh.faces == 0).any(dim=1))[0])
    others = [v for v in mesh.faces[face].tolist() if v != 0]
    far_edge_mid = mesh.vertices[others].mean(dim=0)
    mesh.vertices[0] = far_edge_mid + 0.5 * (far_edge_mid - mesh.vertices[0])
    assert flipped_faces(mesh, adj).sum() > 0
    for _ in range(3):
        mesh, _ = cleanup_flipped_faces(mesh, RoarConfig())
        check_manifold(mesh)
    adj = build_adjacency(mesh.faces, mesh.num_vertices)
    assert flipped_faces(mesh, adj).sum() == 0 and mesh.num_faces < before
    normals = face_normals(mesh.vertices, mesh.faces)
    assert ((normals * mesh.vertices[mesh.faces].mean(dim=1)).sum(dim=1) > 0).all()


def test_cleanup_leaves_a_healthy_mesh_alone():
    mesh = icosphere(2)
    cleaned, done = cleanup_flipped_faces(mesh)
    assert done == 0 and torch.equal(cleaned.faces, mesh.faces) and torch.equal(cleaned.vertices, mesh.vertices)


@pytest.mark.cuda
def test_round_on_cuda_matches_cpu_counts():
    mesh = icosphere(2)
    sdf_value = sphere_value(radius=1.1)

    def cuda_sdf(points):
        value = points.norm(dim=-1) - 1.1
        return value, points / points.norm(dim=-1, keepdim=True)

    config = RoarConfig(split_threshold=1e-3, max_splits=50)
    cpu_mesh, cpu_stats = roar_round(mesh, with_grad(sdf_value), config)
    gpu_input = SurfaceMesh(
        mesh.vertices.cuda(), mesh.faces.cuda(), mesh.frozen.cuda(),
        {k: v.cuda() for k, v in mesh.vertex_attrs.items()}, {k: v.cuda() for k, v in mesh.face_attrs.items()},
    )
    gpu_mesh, gpu_stats = roar_round(gpu_input, cuda_sdf, config)
    assert gpu_mesh.device.type == "cuda" and gpu_stats.splits == cpu_stats.splits
    check_manifold(gpu_mesh)
    cleaned, _ = cleanup_flipped_faces(gpu_mesh)
    assert cleaned.faces.device.type == "cuda"


def test_independent_selection_is_conflict_free_and_maximal():
    from magicclay.mesh.roar import select_independent, unique_priority

    mesh = icosphere(2)
    adj = build_adjacency(mesh.faces, mesh.num_vertices)
    near = torch.eye(mesh.num_vertices, dtype=torch.bool)
    near[adj.edges[:, 0], adj.edges[:, 1]] = True
    near[adj.edges[:, 1], adj.edges[:, 0]] = True
    for spread in (True, False):
        members = adj.edges[torch.randperm(adj.num_edges)[:200]]
        priority = unique_priority(torch.rand(members.shape[0]))
        chosen = select_independent(priority, members, mesh.num_vertices, adj.edges if spread else None)
        touching = near if spread else torch.eye(mesh.num_vertices, dtype=torch.bool)
        conflict = touching[members[:, :, None, None], members[None, None, :, :]].any(dim=(1, 3))
        winners = torch.nonzero(chosen).squeeze(1)
        pairwise = conflict[winners][:, winners]
        assert not (pairwise & ~torch.eye(winners.numel(), dtype=torch.bool)).any()
        assert conflict[~chosen][:, chosen].any(dim=1).all(), "every loser conflicts with a winner"


def test_collapse_candidates_respect_frozen_and_boundary_rules():
    from magicclay.mesh.roar import collapse_candidates, collapse_costs

    mesh = grid_mesh(6)
    mesh.frozen[torch.rand(mesh.num_vertices) < 0.4] = True
    adj = build_adjacency(mesh.faces, mesh.num_vertices)
    costs = collapse_costs(mesh.vertices, mesh.faces, adj)
    everything = torch.ones(mesh.num_faces, dtype=torch.bool)
    nothing = torch.zeros(mesh.num_vertices, dtype=torch.bool)
    edge_ids, removed, kept, _ = collapse_candidates(mesh, adj, costs, everything, nothing, float("inf"))
    assert edge_ids.numel() > 0
    assert not mesh.frozen[removed].any() and not adj.boundary_vertex[removed].any()
    assert not adj.boundary_edge[edge_ids].any()
    both_frozen = mesh.frozen[adj.edges].all(dim=1)
    assert not both_frozen[edge_ids].any()
    onto_frozen = mesh.frozen[kept]
    assert onto_frozen.any(), "edges with one frozen end are candidates, collapsing onto it"
