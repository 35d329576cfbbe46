"""The fold clean-up: spikes relaxed, everything else left with its bits."""

from __future__ import annotations

import torch
import trimesh

from magicclay.mesh.cleanup import smooth_folds
from magicclay.mesh.quality import FOLD_ANGLE_DEG, dihedral_angles


def spiked_grid() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, int]:
    """A flat 9x9 grid whose middle vertex is pulled up into a spike; its rim is frozen."""
    grid = trimesh.creation.box(extents=(1.0, 1.0, 0.0)).subdivide().subdivide().subdivide()
    top = grid.face_normals[:, 2] > 0.5
    patch = trimesh.Trimesh(grid.vertices, grid.faces[top], process=True)
    vertices = torch.tensor(patch.vertices, dtype=torch.float32)
    faces = torch.tensor(patch.faces, dtype=torch.int64)
    middle = int(torch.argmin(vertices[:, :2].norm(dim=1)))
    vertices[middle, 2] = 0.5
    rim = (vertices[:, :2].abs() > 0.49).any(dim=1)
    return vertices, faces, ~rim, middle


def folded(vertices, faces) -> int:
    angles, _, region = dihedral_angles(vertices.double(), faces, torch.ones(len(faces), dtype=torch.bool))
    return int(((angles > FOLD_ANGLE_DEG) & region).sum())


def test_a_spike_is_relaxed_and_the_frozen_rim_keeps_its_bits():
    vertices, faces, movable, middle = spiked_grid()
    assert folded(vertices, faces) > 0
    cleaned = smooth_folds(vertices, faces, movable, rounds=10)
    assert folded(cleaned, faces) == 0
    assert torch.equal(cleaned[~movable], vertices[~movable])
    assert cleaned[middle, 2] < vertices[middle, 2]


def test_an_unfolded_surface_and_zero_rounds_change_nothing():
    vertices, faces, movable, middle = spiked_grid()
    assert torch.equal(smooth_folds(vertices, faces, movable, rounds=0), vertices)
    flat = vertices.clone()
    flat[middle, 2] = 0.0
    assert torch.equal(smooth_folds(flat, faces, movable, rounds=10), flat)


def test_folds_among_fixed_vertices_are_left_alone():
    vertices, faces, _, _ = spiked_grid()
    nothing = torch.zeros(len(vertices), dtype=torch.bool)
    assert torch.equal(smooth_folds(vertices, faces, nothing, rounds=10), vertices)


def test_curved_midpoints_follow_a_circle_to_fourth_order():
    """On a circle with its radial normals the curve's midpoint misses the arc's by O(α⁴) (the
    chord's by O(α²)): halving the edge's angle divides the miss by about 16."""
    import math

    from magicclay.mesh.cleanup import curved_midpoints

    def miss(half_angle: float) -> float:
        ends = torch.tensor([[-math.sin(half_angle), math.cos(half_angle), 0.0],
                             [math.sin(half_angle), math.cos(half_angle), 0.0]], dtype=torch.float64)
        return float(1.0 - curved_midpoints(ends, ends.clone(), torch.tensor([[0, 1]]))[0].norm())

    assert 14.0 < miss(0.4) / miss(0.2) < 18.0
    assert miss(0.4) < 0.15 * (1.0 - math.cos(0.4)), "a ninth of the chord midpoint's miss at a 46° edge"


def coarse_capped_sphere():
    """A 20-face icosahedron with its upper faces selected: its edges bend 41.8° apiece."""
    from dataclasses import replace

    from magicclay.mesh.surface import frozen_from_selection
    from tests.mesh.helpers import icosphere

    mesh = icosphere(0)
    selected = mesh.vertices[mesh.faces].mean(dim=1)[:, 2] > 0.0
    return replace(mesh, frozen=frozen_from_selection(mesh.faces, selected, mesh.num_vertices))


def sharpest_edge(mesh, away_from_kept: bool = False) -> float:
    angles, edges, region = dihedral_angles(mesh.vertices.double(), mesh.faces, ~mesh.fully_frozen_faces())
    if away_from_kept:
        region &= ~mesh.frozen[edges].any(dim=1)
    return float(angles[region].max())


def test_creases_on_a_coarse_sphere_are_shared_out_and_the_kept_faces_keep_their_bits():
    from magicclay.mesh.cleanup import refine_creases
    from magicclay.mesh.quality import CREASE_ANGLE_DEG
    from tests.mesh.helpers import check_manifold, euler_characteristic

    mesh = coarse_capped_sphere()
    before = sharpest_edge(mesh)
    assert before > CREASE_ANGLE_DEG
    refined = refine_creases(mesh, rounds=6, min_edge_length=0.2)
    check_manifold(refined)
    assert euler_characteristic(refined) == euler_characteristic(mesh) == 2
    assert refined.num_faces > mesh.num_faces
    assert torch.equal(refined.vertices[: mesh.num_vertices], mesh.vertices)
    kept = mesh.fully_frozen_faces()
    assert torch.equal(refined.faces[: mesh.num_faces][kept], mesh.faces[kept])
    assert not refined.frozen[mesh.num_vertices:].any()
    new = refined.vertices[mesh.num_vertices:]
    assert (new.norm(dim=1) - 1.0).abs().max() < 0.08, "new points lie near the sphere, not on its chords"
    # The kept faces' own bend stays at the border; inside it, every crease got softer.
    assert sharpest_edge(refined, away_from_kept=True) < 0.75 * before


def test_no_round_no_crease_and_designed_creases_change_nothing():
    from magicclay.mesh.cleanup import refine_creases

    mesh = coarse_capped_sphere()
    assert refine_creases(mesh, rounds=0, min_edge_length=0.0) is mesh
    assert refine_creases(mesh, rounds=6, min_edge_length=10.0) is mesh, "every edge is below the floor"
    creases = mesh.vertices[mesh.faces].mean(dim=1)
    assert refine_creases(mesh, rounds=6, min_edge_length=0.0, designed=creases, designed_radius=2.0) is mesh
