"""The cage in the loop: the limit surface as a differentiable sparse map of the editable points."""

from __future__ import annotations

import numpy as np
import torch

from magicclay.hybrid.cage import CageState, limit_surface
from magicclay.hybrid.normalize import Normalization
from magicclay.mesh.subdivision import SubdivisionCage, SubdivisionRules, polygon_edges, refine
from magicclay.mesh.surface import SurfaceMesh
from tests.usd.helpers import quad_sphere


def cage_and_surface(dtype=torch.float64):
    points, quads, _ = quad_sphere(2)
    counts, indices = np.full(len(quads), 4), quads.ravel()
    refinement = refine(counts, indices, len(points), SubdivisionRules(), 2)
    frozen = torch.ones(len(points), dtype=torch.bool)
    frozen[torch.from_numpy(np.unique(quads[:3]))] = False  # three polygons' points move
    cage = SurfaceMesh(torch.from_numpy(points).to(dtype), torch.from_numpy(quads[:, :3].copy()), frozen,
                       {"source_index": torch.arange(len(points))})
    surface_points = torch.from_numpy(refinement.stencil @ points.astype(np.float64)).to(dtype)
    surface = SurfaceMesh(surface_points, torch.from_numpy(refinement.triangles), torch.zeros(len(surface_points), dtype=torch.bool),
                          {"source_index": torch.arange(len(surface_points))})
    return SubdivisionCage(cage, counts, indices, polygon_edges(counts, indices), refinement.stencil), surface


def test_the_surface_is_differentiable_in_the_cage():
    cage, surface = cage_and_surface()
    state = CageState.of(cage, surface, Normalization(torch.zeros(3, dtype=torch.float64), 1.0))
    points = state.mesh.vertices.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda p: state.surface(p), (points,))


def test_unreached_surface_vertices_keep_their_bits():
    cage, surface = cage_and_surface(torch.float32)
    state = CageState.of(cage, surface, Normalization(torch.zeros(3), 1.0))
    moved = state.mesh.vertices.clone()
    moved[state.editable] += 0.05
    result = state.surface(moved)
    reached = torch.from_numpy(cage.moving())
    assert torch.equal(result[~reached], surface.vertices[~reached])
    assert (result[reached] != surface.vertices[reached]).any(dim=1).all()


def test_the_finished_cage_and_its_limit_surface_keep_the_input_bits_where_nothing_moved():
    cage, surface = cage_and_surface(torch.float32)
    frame = Normalization(torch.tensor([0.1, -0.2, 0.3]), 1.7)
    framed = surface.with_vertices(frame.to_frame(surface.vertices))
    state = CageState.of(cage, framed, frame)
    first = state.editable[0]
    state.mesh.vertices[first] += 0.01
    finished = state.finished(frame, cage.mesh)
    unmoved = torch.ones(len(finished.vertices), dtype=torch.bool)
    unmoved[first] = False
    assert torch.equal(finished.vertices[unmoved], cage.mesh.vertices[unmoved])
    limit = limit_surface(cage, finished, surface)
    column = torch.from_numpy(np.asarray(cage.stencil[:, first.item()].todense()).ravel() != 0)
    assert torch.equal(limit.vertices[~column], surface.vertices[~column])
    assert (limit.vertices[column] != surface.vertices[column]).any(dim=1).all()
