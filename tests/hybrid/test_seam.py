"""The seam: the freeze pool's band (full weight on kept faces, fading over the band's rings),
and a prompt edit of a partial selection leaving its border smoothly."""

from __future__ import annotations

import torch

from magicclay.hybrid.config import EditConfig, apply_overrides
from magicclay.hybrid.loop import freeze_pool, seam_weights
from magicclay.mesh.adjacency import build_adjacency
from tests.hybrid.helpers import cap_input, tiny_config
from tests.mesh.helpers import grid_mesh


def selected_square():
    """A 10 x 10 grid whose centre square of faces is selected (the rest is kept)."""
    mesh = grid_mesh(10, dtype=torch.float64)
    centre = mesh.vertices[mesh.faces].mean(dim=1)[:, :2]
    selected = ((centre - 0.5).abs() < 0.35).all(dim=1)
    mesh.frozen = torch.zeros(mesh.num_vertices, dtype=torch.bool)
    mesh.frozen[mesh.faces[~selected].reshape(-1)] = True
    return mesh, selected


def test_weights_fade_over_the_band():
    mesh, selected = selected_square()
    weights = seam_weights(mesh, build_adjacency(mesh.faces, mesh.num_vertices).edges, 2)
    assert (weights[mesh.fully_frozen_faces()] == 1).all()
    assert set(weights[~mesh.fully_frozen_faces()].double().mul(3).round().tolist()) == {2.0, 1.0, 0.0}
    deep = selected & ((mesh.vertices[mesh.faces].mean(dim=1)[:, :2] - 0.5).abs() < 0.1).all(dim=1)
    assert (weights[deep] == 0).all(), "the middle of the selection is free"
    none = seam_weights(mesh, build_adjacency(mesh.faces, mesh.num_vertices).edges, 0)
    assert torch.equal(none > 0, mesh.fully_frozen_faces()), "0 rings is the paper's hard border"


def test_pool_lies_on_the_input_with_its_weights():
    mesh, _ = selected_square()
    config = apply_overrides(EditConfig(), {"loss": {"freeze_samples": 2000}})
    points, weights = freeze_pool(mesh, config)
    assert len(points) == 2 * 2000 == len(weights)
    assert torch.allclose(points[:, 2], torch.zeros(len(points), dtype=points.dtype)), "on the input surface"
    assert set(weights.double().mul(3).round().unique().tolist()) <= {3.0, 2.0, 1.0}
    assert (weights == 1).any() and (weights < 1).any()


# A CI-sized prompt edit: the shape prior works at 32², so the renders need no more.
PROMPT_EDIT = dict(schedule={"iterations": 100, "warmup_iterations": 20, "roar_every": 20},
                   sdf={"levels": 12, "log2_table_size": 16, "fit_steps": 100, "fit_batch": 4096, "fit_pool": 1 << 15},
                   render={"mesh_resolution": 32, "sdf_resolution": 32, "volume_samples": 32, "batch": 2},
                   loss={"freeze_samples": 20_000})


def test_a_prompt_edit_of_a_sphere_cap_leaves_its_border_smoothly():
    """The bundled prior pulls a sphere's selected top cap toward "a ball with a horn on top";
    the freeze loss must hold the kept sphere against that pull, or the mesh next to the frozen
    vertices follows the moved SDF into a crease (at the authors' freeze weight, 1000, this edit's
    seam ridge is 30°; docs/experiments.md, "Why the border creased")."""
    from magicclay.guidance.score_distillation import load_diffusion_model, sds_pair
    from magicclay.guidance.shape_prior import bundled_prior
    from magicclay.hybrid.config import QualityConfig
    from magicclay.hybrid.loop import run
    from magicclay.mesh.quality import measure_quality

    config = tiny_config(**PROMPT_EDIT)
    edit_input = cap_input(subdivisions=3, cap=0.15)
    model = load_diffusion_model(bundled_prior(), "cpu", config.sds_low)
    result = run(edit_input, sds_pair(model, "a ball with a horn on top", config.sds_low, config.sds_high), config)
    quality = measure_quality(result.mesh, edit_input.surface_mesh())
    assert quality.seam_ridge_p95_deg <= QualityConfig().max_seam_ridge_deg
    assert quality.folded_edges == 0 and quality.self_intersecting == 0


def test_the_soft_selection_is_zero_on_the_kept_surface_and_one_deep_inside():
    from magicclay.hybrid.loop import soft_selection

    mesh = cap_input(subdivisions=3, cap=0.15).surface_mesh()
    assert soft_selection(mesh, tiny_config(loss={"soft_selection": 0.0})) is None, "0 turns it off"
    weight = soft_selection(mesh, tiny_config())
    kept = mesh.vertices[mesh.frozen & (mesh.vertices[:, 1] < 0.1)]
    on_kept, _ = weight.value_and_gradient(kept)
    assert on_kept.abs().max() == 0, "the field is the bias there, whatever the residual"
    top, _ = weight.value_and_gradient(torch.tensor([[0.0, 0.5, 0.0]]))
    assert top.item() == 1.0
    selected = mesh.vertices[~mesh.frozen]
    inside, _ = weight.value_and_gradient(selected)
    assert ((inside > 0) & (inside < 1)).any(), "a blend, not a step"
    assert inside[selected[:, 1] < 0.25].mean() < inside[selected[:, 1] > 0.35].mean()


def test_node_distances_search_only_near_blocks_and_match_a_full_search():
    import numpy as np
    from scipy.spatial import cKDTree

    from magicclay.hybrid.loop import node_distances

    generator = np.random.default_rng(4)
    directions = generator.normal(size=(3000, 3))
    surface = 0.5 * directions / np.linalg.norm(directions, axis=1, keepdims=True)
    points = np.concatenate([surface, [[1.3, -1.2, 0.95]]])  # one beyond the grid's last nodes
    # A point 0.175 from the node at x = -0.125, whose block index rounds down a whole block.
    rounding = np.array([[0.05, 0.0, 0.0]])
    for cloud, nodes, bound in ((points, 33, 0.1), (points, 20, 0.27), (points, 9, 5.0),
                                (rounding, 33, 0.17500000000000002)):
        axis = np.linspace(-1.0, 1.0, nodes)
        z, y, x = np.meshgrid(axis, axis, axis, indexing="ij")
        full, _ = cKDTree(cloud).query(np.stack([x, y, z], -1).reshape(-1, 3), distance_upper_bound=bound)
        assert np.array_equal(node_distances(cloud, axis, bound), full.reshape(z.shape))
