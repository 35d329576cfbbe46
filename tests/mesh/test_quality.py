"""Quality figures: self-intersections against MeshLab's (pymeshlab) as the oracle, folds,
slivers and the seam ridge on constructed cases."""

from __future__ import annotations

import math

import numpy as np
import pymeshlab
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from magicclay.mesh import SurfaceMesh
from magicclay.mesh.quality import measure_quality, min_corner_angles, self_intersecting_faces
from tests.mesh.helpers import grid_mesh, icosphere


def meshlab_self_intersections(vertices: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    meshes = pymeshlab.MeshSet()
    meshes.add_mesh(pymeshlab.Mesh(vertices.double().numpy(), faces.numpy().astype(np.int32)))
    meshes.compute_selection_by_self_intersections_per_face()
    return torch.from_numpy(meshes.current_mesh().face_selection_array().copy())


def crumpled_sphere(seed: int, amplitude: float, subdivisions: int = 2) -> SurfaceMesh:
    """An icosphere whose vertices were pushed along random directions: folds and crossings."""
    mesh = icosphere(subdivisions, dtype=torch.float64)
    generator = torch.Generator().manual_seed(seed)
    mesh.vertices += amplitude * torch.randn(mesh.vertices.shape, generator=generator, dtype=torch.float64)
    return mesh


@settings(max_examples=12, deadline=None)
@given(st.integers(0, 2**16), st.sampled_from([0.0, 0.02, 0.05, 0.1, 0.3]))
def test_self_intersections_match_meshlab(seed, amplitude):
    mesh = crumpled_sphere(seed, amplitude)
    everything = torch.ones(mesh.num_faces, dtype=torch.bool)
    ours = self_intersecting_faces(mesh.vertices, mesh.faces, everything)
    assert torch.equal(ours, meshlab_self_intersections(mesh.vertices, mesh.faces))


def test_region_restricts_the_faces_tested_not_the_partners():
    mesh = crumpled_sphere(3, 0.1)
    region = mesh.vertices[mesh.faces].mean(dim=1)[:, 1] > 0
    ours = self_intersecting_faces(mesh.vertices, mesh.faces, region)
    assert torch.equal(ours[region], meshlab_self_intersections(mesh.vertices, mesh.faces)[region])


def test_clean_sphere_scores_zero_everywhere():
    mesh = icosphere(3, dtype=torch.float64)
    mesh.frozen[mesh.vertices[:, 2] < 0.3] = True
    figures = measure_quality(mesh, mesh)
    assert figures.region_faces > 0
    assert figures.self_intersecting == 0 and figures.folded_edges == 0 and figures.slivers == 0
    assert figures.seam_ridge_p95_deg == 0


def test_fold_sliver_and_ridge_figures_on_a_grid():
    original = grid_mesh(8, dtype=torch.float64)
    centre = original.vertices[:, :2] - 0.5
    inside = centre.abs().amax(dim=1) < 0.3
    original.frozen = ~inside
    result = SurfaceMesh(original.vertices.clone(), original.faces, original.frozen.clone(), {}, {})
    # The first ring inside the border rises steeply: a ridge along the seam, folds across it.
    ring = inside & (centre.abs().amax(dim=1) > 0.2)
    result.vertices[ring, 2] = 0.2
    figures = measure_quality(result, original)
    assert figures.seam_ridge_p95_deg > 40
    assert 0 < figures.folded_edges < 1
    assert figures.self_intersecting == 0 and figures.slivers == 0
    flat = measure_quality(original, original)
    assert flat.seam_ridge_p95_deg == 0 and flat.folded_edges == 0


def test_min_corner_angles():
    vertices = torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0.5, 0.05, 0]], dtype=torch.float64)
    angles = min_corner_angles(vertices, torch.tensor([[0, 1, 2], [0, 1, 3]]))
    assert math.isclose(float(angles[0]), 45.0, rel_tol=1e-9)
    assert math.isclose(float(angles[1]), math.degrees(math.atan(0.1)), rel_tol=1e-6)


def test_far_geometry_does_not_change_the_figures():
    """The figures judge the region's neighbourhood (`near_region`): a distant sphere appended
    to the mesh changes nothing, a crossing face inside the region's box is still found."""
    original = grid_mesh(8, dtype=torch.float64)
    centre = original.vertices[:, :2] - 0.5
    original.frozen = ~(centre.abs().amax(dim=1) < 0.3)
    result = SurfaceMesh(original.vertices.clone(), original.faces, original.frozen.clone(), {}, {})
    result.vertices[~original.frozen, 2] = 0.05 * torch.rand(int((~original.frozen).sum()), generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    far = icosphere(2, dtype=torch.float64)
    far.vertices += 10.0
    far.frozen[:] = True

    def with_far(mesh: SurfaceMesh) -> SurfaceMesh:
        offset = mesh.num_vertices
        return SurfaceMesh(torch.cat([mesh.vertices, far.vertices]), torch.cat([mesh.faces, far.faces + offset]),
                           torch.cat([mesh.frozen, far.frozen]), {}, {})

    assert measure_quality(with_far(result), with_far(original)) == measure_quality(result, original)
    spike = result.vertices[~result.frozen][0].clone()
    blade = torch.stack([spike + torch.tensor([0.0, 0.0, -0.5], dtype=torch.float64),
                         spike + torch.tensor([0.05, 0.0, 0.5], dtype=torch.float64),
                         spike + torch.tensor([-0.05, 0.0, 0.5], dtype=torch.float64)])

    def with_blade(mesh: SurfaceMesh) -> SurfaceMesh:
        mesh = with_far(mesh)
        return SurfaceMesh(torch.cat([mesh.vertices, blade]), torch.cat([mesh.faces, torch.arange(3)[None] + mesh.num_vertices]),
                           torch.cat([mesh.frozen, torch.ones(3, dtype=torch.bool)]), {}, {})

    assert measure_quality(with_blade(result), with_blade(original)).self_intersecting > 0


def _plateau(rings_in: int):
    """A flat 16 x 16 grid whose region (the middle 12 x 12 vertices) holds a raised plateau from
    `rings_in` rings inside the selection border: the seam is flat, the plateau's rim creased."""
    original = grid_mesh(16, dtype=torch.float64)
    step = original.vertices[:, :2].sub(0.5).abs().amax(dim=1).mul(16).round()
    original.frozen = step > 5
    result = SurfaceMesh(original.vertices.clone(), original.faces, original.frozen.clone(), {}, {})
    result.vertices[step <= 5 - rings_in, 2] = 0.1
    return measure_quality(result, original)


def test_a_crease_a_few_rings_inside_the_border_is_reported():
    near = _plateau(rings_in=2)
    assert near.seam_ridge_p95_deg == 0, "the seam's own edges are flat"
    assert near.border_crease_deg > 30 and near.input_border_crease_deg == 0
    assert _plateau(rings_in=5).border_crease_deg == 0, "a crease deep inside the region is the edit's shape"


def test_border_creases_count_the_band_edges_past_smooth_shading():
    """The plateau's rim two rings inside the border: a share of the band's edges bends past
    30°, none of them the input's, so all of it is the edit's and the gate refuses it."""
    from magicclay.hybrid.config import QualityConfig

    near = _plateau(rings_in=2)
    assert near.border_creases > QualityConfig().max_border_creases and near.input_border_creases == 0
    assert near.border_creases_unexcused == near.border_creases
    refused = QualityConfig().judge(near.to_dict())
    assert "border_creases" in refused and refused["border_creases"].startswith("border_creases ")
    assert len(near.faces["border_creases"]) > 0, "the refusal can name the faces"
    assert _plateau(rings_in=5).border_creases == 0


def test_an_input_crease_excuses_the_same_crease_in_the_result():
    """The input already had the plateau: the result's rim is the input's own, not the edit's."""
    original = grid_mesh(16, dtype=torch.float64)
    step = original.vertices[:, :2].sub(0.5).abs().amax(dim=1).mul(16).round()
    original.frozen = step > 5
    original.vertices[step <= 3, 2] = 0.1
    result = SurfaceMesh(original.vertices.clone(), original.faces, original.frozen.clone(), {}, {})
    result.vertices[step <= 1, 2] = 0.12
    figures = measure_quality(result, original)
    assert figures.border_creases > 0 and figures.input_border_creases > 0
    assert figures.border_creases_unexcused == 0
