"""Alternating mesh steps and ROAR rounds grow an icosphere into a sphere with a horn."""

from __future__ import annotations

import math

import pytest
import torch

from magicclay.mesh import SurfaceMesh
from magicclay.mesh.adjacency import build_adjacency, uniform_laplacian
from magicclay.mesh.geometry import face_areas
from magicclay.mesh.optim import MeshAdamConfig, adam_step
from magicclay.mesh.roar import RoarConfig, cleanup_flipped_faces, roar_round
from magicclay.mesh.surface import frozen_from_selection
from tests.mesh.helpers import (
    CONE_APEX_HEIGHT,
    CONE_HALF_ANGLE,
    capped_cone_value,
    check_manifold,
    euler_characteristic,
    horn_value,
    icosphere,
    sphere_value,
    with_grad,
)

ITERATIONS = 80
ROAR_EVERY = 10
SMOOTHNESS = 0.5
# The horn is one unit tall with a sharp tip on a coarse sphere: long, lightly smoothed steps
# grow it within the budget.
STEP = MeshAdamConfig(lr=0.05, smoothing=5.0)
SPLIT_THRESHOLD = 0.01
TARGET_POINTS = 1200
EVAL_POINTS = 6000
SPHERE_SHARE = 0.7
HORN_REGION_Z = 1.0
FLAT_REGION_Z = -0.5
EDITABLE_ABOVE_Z = 0.3


def horn_surface_points(count: int, generator: torch.Generator) -> torch.Tensor:
    """Points on the boundary of sphere union cone (sphere part outside the cone and
    cone part outside the sphere)."""
    sphere = torch.randn(int(count * SPHERE_SHARE), 3, generator=generator)
    sphere = sphere / sphere.norm(dim=1, keepdim=True)
    sphere = sphere[capped_cone_value(sphere) > 0]
    cone_count = count - int(count * SPHERE_SHARE)
    # Uniform by area on the lateral surface: the radius grows linearly from the apex.
    depth = CONE_APEX_HEIGHT * torch.rand(cone_count, generator=generator).sqrt()
    angle = 2 * math.pi * torch.rand(cone_count, generator=generator)
    radius = depth * math.tan(CONE_HALF_ANGLE)
    cone = torch.stack((radius * torch.cos(angle), radius * torch.sin(angle), CONE_APEX_HEIGHT - depth), dim=1)
    cone = cone[sphere_value()(cone) > 0]
    return torch.cat((sphere, cone))


def chamfer(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    distances = torch.cdist(a, b)
    return distances.min(dim=1).values.square().mean() + distances.min(dim=0).values.square().mean()


def surface_samples(mesh: SurfaceMesh, count: int, generator: torch.Generator) -> torch.Tensor:
    areas = face_areas(mesh.vertices, mesh.faces)
    faces = torch.multinomial(areas, count, replacement=True, generator=generator)
    u = torch.rand(count, 2, generator=generator)
    outside = u.sum(dim=1) > 1
    u[outside] = 1 - u[outside]
    corners = mesh.vertices[mesh.faces[faces]]
    return corners[:, 0] + u[:, :1] * (corners[:, 1] - corners[:, 0]) + u[:, 1:] * (corners[:, 2] - corners[:, 0])


def fit(mesh: SurfaceMesh, target: torch.Tensor) -> SurfaceMesh:
    """Vertex Chamfer to target points plus Laplacian smoothing, Adam steps, ROAR rounds."""
    sdf_fn = with_grad(horn_value)
    # The test grows the horn from a 320-face sphere, whose faces need splitting for the cone's
    # curvature well below the hybrid's default threshold (tuned for meshes as fine as Spot's).
    config = RoarConfig.for_input(mesh.num_faces, extra_faces=1500, split_threshold=SPLIT_THRESHOLD)
    for iteration in range(1, ITERATIONS + 1):
        vertices = mesh.vertices.detach().requires_grad_(True)
        edges = build_adjacency(mesh.faces, mesh.num_vertices).edges
        loss = chamfer(vertices, target) + SMOOTHNESS * uniform_laplacian(vertices, edges).square().sum(dim=1).mean()
        (grad,) = torch.autograd.grad(loss, vertices)
        mesh = adam_step(mesh, grad, iteration, STEP)
        mesh, _ = cleanup_flipped_faces(mesh, config)
        if iteration % ROAR_EVERY == 0:
            mesh, _ = roar_round(mesh, sdf_fn, config)
    return mesh


def mean_face_area(mesh: SurfaceMesh, region: torch.Tensor) -> float:
    return float(face_areas(mesh.vertices, mesh.faces)[region].mean())


@pytest.fixture(scope="module")
def target():
    return horn_surface_points(TARGET_POINTS, torch.Generator().manual_seed(1))


@pytest.fixture(scope="module")
def evaluation():
    return horn_surface_points(EVAL_POINTS, torch.Generator().manual_seed(2))


def check_converged(start: SurfaceMesh, mesh: SurfaceMesh, evaluation: torch.Tensor) -> None:
    generator = torch.Generator().manual_seed(3)
    before = chamfer(surface_samples(start, EVAL_POINTS, generator), evaluation)
    after = chamfer(surface_samples(mesh, EVAL_POINTS, generator), evaluation)
    assert after * 5 <= before, (float(before), float(after))
    centroid_z = mesh.vertices[mesh.faces].mean(dim=1)[:, 2]
    horn, flat = centroid_z > HORN_REGION_Z, centroid_z < FLAT_REGION_Z
    assert horn.sum() > 0 and mean_face_area(mesh, horn) < mean_face_area(mesh, flat)
    check_manifold(mesh)
    assert euler_characteristic(mesh) == euler_characteristic(start)


def test_mesh_grows_a_horn_with_finer_faces_on_it(target, evaluation):
    start = icosphere(2)
    mesh = fit(start, target)
    check_converged(start, mesh, evaluation)


def test_frozen_base_is_untouched_while_the_horn_grows(target, evaluation):
    start = icosphere(2)
    selected = start.vertices[start.faces].mean(dim=1)[:, 2] > EDITABLE_ABOVE_Z
    start.frozen = frozen_from_selection(start.faces, selected, start.num_vertices)
    mesh = fit(start, target)
    check_converged(start, mesh, evaluation)

    source = mesh.vertex_attrs["source_index"]
    frozen_ids = source[mesh.frozen]
    assert torch.equal(torch.sort(frozen_ids).values, torch.nonzero(start.frozen).squeeze(1))
    assert torch.equal(mesh.vertices[mesh.frozen], start.vertices[frozen_ids])
    kept_faces = mesh.face_attrs["face_id"][mesh.fully_frozen_faces()]
    start_full = torch.nonzero(start.fully_frozen_faces()).squeeze(1)
    assert torch.equal(torch.sort(kept_faces).values, start_full)
    rebuilt = source[mesh.faces[mesh.fully_frozen_faces()]]
    assert torch.equal(rebuilt, start.faces[kept_faces])
