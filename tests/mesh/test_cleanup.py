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
