"""Curvature figures of the known-answer experiments, against shapes whose answer is known."""

import math

import pytest
import torch
import trimesh

from magicclay.mesh.metrics import mean_curvature, region_curvature


@pytest.mark.parametrize("radius", [0.5, 2.0])
def test_mean_curvature_of_a_sphere_is_one_over_its_radius(radius):
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=radius)
    curvature, area = mean_curvature(torch.tensor(sphere.vertices), torch.tensor(sphere.faces))
    # Per vertex within 15% (the icosahedron's 12 five-valent vertices have lopsided areas), on average within 1%.
    torch.testing.assert_close(curvature, torch.full_like(curvature, 1.0 / radius), rtol=0.15, atol=0.0)
    assert math.isclose(float((curvature * area).sum() / area.sum()), 1.0 / radius, rel_tol=0.01)
    assert math.isclose(float(area.sum()), sphere.area, rel_tol=1e-9)


def test_a_plane_has_no_curvature_and_a_hollow_has_negative_curvature():
    grid = trimesh.creation.box().subdivide_to_size(0.1)
    curvature, _ = mean_curvature(torch.tensor(grid.vertices), torch.tensor(grid.faces))
    # Inside a face of the box (away from its edges) the surface is flat.
    inner = torch.tensor((abs(grid.vertices) < 0.45).sum(axis=1) == 2)
    assert curvature[inner].abs().max() < 1e-9
    sphere = trimesh.creation.icosphere(subdivisions=3)
    inverted = torch.tensor(sphere.faces[:, ::-1].copy())
    assert (mean_curvature(torch.tensor(sphere.vertices), inverted)[0] < 0).all()


def test_spikes_raise_roughness_and_keep_a_sphere_smooth():
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.5)
    vertices, faces = torch.tensor(sphere.vertices), torch.tensor(sphere.faces)
    everywhere = torch.ones(len(vertices), dtype=torch.bool)
    mean, rough = region_curvature(*mean_curvature(vertices, faces), everywhere)
    spiked = vertices.clone()
    spiked[::40] *= 1.4
    spiked_mean, spiked_rough = region_curvature(*mean_curvature(spiked, faces), everywhere)
    assert math.isclose(mean, 2.0, rel_tol=0.01) and rough < 0.05
    assert spiked_rough > 10 * rough
