"""The hybrid loop on a tiny input: frozen data exact, deterministic, resumable."""

from __future__ import annotations

import os

import signal
from dataclasses import replace

import pytest
import torch

from magicclay.errors import Interrupted, OptimizationError
from magicclay.hybrid.events import FIT_PHASE, LossHistory, LossLog, ProgressPrinter
from magicclay.hybrid.loop import run
from magicclay.mesh.weld import edge_statistics
from tests.hybrid.helpers import CancelAt, cap_input, tiny_config


def _reference_guidance():
    from magicclay.guidance.target_renders import ReferenceGuidance
    from magicclay.hybrid.renders import mesh_target_fn

    taller = cap_input().mesh
    vertices = taller.vertices.clone()
    vertices[:, 1] = torch.where(vertices[:, 1] > 0.3, vertices[:, 1] * 1.3, vertices[:, 1])
    return ReferenceGuidance(mesh_target_fn(vertices * 1.4, taller.faces), weights={"opacity": 1.0, "normal": 1.0})


def test_frozen_vertices_exact_and_manifold():
    edit_input = cap_input()
    history = LossHistory()
    result = run(edit_input, _reference_guidance(), tiny_config(), [history])
    mesh, original = result.mesh, edit_input.mesh
    source = mesh.vertex_attrs["source_index"]
    frozen = mesh.frozen & (source >= 0)
    assert frozen.sum() == original.frozen.sum()
    assert torch.equal(mesh.vertices[frozen], original.vertices[source[frozen]])
    assert edge_statistics(mesh.faces)["non_manifold_edges"] == 0
    assert history.iterations == list(range(1, 7))
    assert "guidance_low" in history.terms and "freeze" in history.terms
    assert torch.isfinite(result.appearance(mesh.vertices[:5])).all()


def test_fit_steps_are_reported_then_iterations(tmp_path):
    phases = []
    printed = tmp_path / "progress.txt"
    with printed.open("w") as stream:
        run(cap_input(), _reference_guidance(), tiny_config(), [lambda e: phases.append(e.phase),
                                                               ProgressPrinter(stream, every_seconds=0.0)])
    fit_steps = tiny_config().sdf.fit_steps
    assert phases[:fit_steps] == [FIT_PHASE] * fit_steps and FIT_PHASE not in phases[fit_steps:]
    lines = printed.read_text().splitlines()
    assert lines[0].startswith("[fit] iter 1/")
    assert any(line.startswith(("[warmup] iter 1/", "[guided] iter 1/")) for line in lines)


def test_a_terminal_gets_one_updating_line_per_phase_and_the_log_every_term(tmp_path):
    import io
    import json

    class Terminal(io.StringIO):
        def isatty(self):
            return True

    terminal, log = Terminal(), tmp_path / "losses.jsonl"
    run(cap_input(), _reference_guidance(), tiny_config(), [ProgressPrinter(terminal, every_seconds=0.0), LossLog(log)])
    shown = terminal.getvalue()
    assert "\r" in shown and shown.count("\n") <= 3, "fit, warm-up and guided: one line each, redrawn in place"
    assert "guided" in shown and "total" in shown and "faces" in shown and "guidance_low" not in shown
    events = [json.loads(line) for line in log.read_text().splitlines()]
    config = tiny_config()
    assert len(events) == config.sdf.fit_steps + config.schedule.iterations
    assert "guidance_low" in events[-1]["losses"] and events[-1]["iteration"] == config.schedule.iterations


def test_cancel_during_the_fit_stops_cleanly():
    at = CancelAt(2, fit=True)
    with pytest.raises(Interrupted, match="SDF fit") as stopped:
        run(cap_input(), _reference_guidance(), tiny_config(), [at], cancel=at.cancel)
    assert stopped.value.checkpoint is None


def test_the_loop_leaves_signals_to_its_host():
    """A host application owns SIGINT/SIGTERM: the run neither installs nor changes a handler."""
    seen = []
    before = signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)
    run(cap_input(), _reference_guidance(), tiny_config(schedule={"iterations": 2, "warmup_iterations": 1}),
        [lambda event: seen.append((signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)))])
    assert set(seen) == {before}


def test_guidance_on_the_mesh_render_is_opt_in():
    history = LossHistory()
    run(cap_input(), _reference_guidance(), tiny_config(loss={"guidance_mesh": 1.0}), [history])
    assert "guidance_mesh" in history.terms and all(v > 0 for v in history.terms["guidance_mesh"][-2:])


class MaskRecorder:
    """A guidance that pulls nothing and keeps the guidance mask of every render it is given."""

    name, resolution_hint = "mask-recorder", 32

    def __init__(self):
        self.masks = []

    def loss(self, renders, cameras, step):
        from magicclay.guidance.protocol import GuidanceOutput

        self.masks.append(renders.get("guidance_mask"))
        return GuidanceOutput(loss=0.0 * renders["opacity"].sum())

    def describe(self):
        return {"name": self.name}

    def state_dict(self):
        return {}

    def load_state_dict(self, state):
        pass


def test_guidance_is_not_asked_to_pull_the_kept_surface():
    """The cap's renders reach the guidance with a mask that is 0 on the kept sphere's pixels
    and 1 elsewhere (the selected cap, the background); `mask_kept_pixels = false` drops it."""
    recorder = MaskRecorder()
    run(cap_input(), recorder, tiny_config())
    assert recorder.masks and all(mask is not None for mask in recorder.masks)
    values = torch.cat([mask.flatten() for mask in recorder.masks])
    assert values.min() == 0 and values.max() == 1 and ((values > 0) & (values < 1)).any(), "area-averaged at low res"
    unmasked = MaskRecorder()
    run(cap_input(), unmasked, tiny_config(loss={"mask_kept_pixels": False}))
    assert unmasked.masks and all(mask is None for mask in unmasked.masks)


def test_pixels_that_show_the_context_are_masked_as_kept():
    """A cropped edit's context is kept surface too: its pixels get mask 0, like a kept face's,
    while the background (no face either) stays 1."""
    from magicclay.hybrid.loop import _masked
    from magicclay.hybrid.renders import CONTEXT_SHOWN, RenderSet

    face_id = torch.tensor([[[0, 1], [-1, -1]]])  # face 0 selected, face 1 kept, then context, background
    shown = torch.tensor([[[False, False], [True, False]]])
    opacity = torch.ones(1, 2, 2, 1)
    mesh = {"face_id": face_id, "opacity": opacity, CONTEXT_SHOWN: shown}
    renders = RenderSet(mesh=mesh, sdf_low={"opacity": opacity}, sdf_high={"opacity": opacity},
                        sdf_low_directions=torch.zeros(1, 2, 2, 3), hit_points=torch.zeros(0, 3))
    _, high, _ = _masked(renders, torch.tensor([False, True]))
    assert high["guidance_mask"][0, :, :, 0].tolist() == [[1.0, 0.0], [0.0, 1.0]]


def test_kept_faces_drawn_with_the_input_texture_teach_the_field_their_colour():
    from types import SimpleNamespace

    import numpy as np

    from tests.hybrid.helpers import sample_triangles

    mesh = cap_input().mesh
    kept = mesh.frozen[mesh.faces].all(dim=1)
    red = SimpleNamespace(uv=np.full((len(mesh.faces), 3, 2), 0.5, dtype=np.float32),
                          image=np.tile(np.array([1.0, 0.0, 0.0], dtype=np.float32), (4, 4, 1)),
                          usable=np.ones(len(mesh.faces), dtype=bool))
    points = sample_triangles(mesh.vertices, mesh.faces[kept], 2000)
    config = tiny_config(schedule={"iterations": 30})
    redness = []
    for texture in (red, None):
        rgb = run(cap_input(), None, config, texture=texture).appearance(points)
        redness.append(float((rgb[:, 0] - rgb[:, 1:].mean(dim=1)).mean()))
    # The untextured field stays near grey; the textured one turns red on the kept surface.
    assert redness[0] > redness[1] + 0.1, redness


def test_same_seed_same_result():
    a = run(cap_input(), _reference_guidance(), tiny_config())
    b = run(cap_input(), _reference_guidance(), tiny_config())
    assert torch.equal(a.mesh.vertices, b.mesh.vertices) and torch.equal(a.mesh.faces, b.mesh.faces)


def test_interrupt_then_resume_matches_uninterrupted(tmp_path):
    config = tiny_config(schedule={"checkpoint_every": 2})
    straight = run(cap_input(), _reference_guidance(), config)
    checkpoint = tmp_path / "run.pt"

    at = CancelAt(3)
    with pytest.raises(Interrupted) as stopped:
        run(cap_input(), _reference_guidance(), config, [at], checkpoint_path=checkpoint, cancel=at.cancel)
    assert stopped.value.checkpoint == checkpoint and checkpoint.exists()
    umask = os.umask(0)
    os.umask(umask)
    assert checkpoint.stat().st_mode & 0o777 == 0o666 & ~umask, "readable by the farm's other users, who resume it"
    assert [p.name for p in tmp_path.iterdir()] == ["run.pt"], "no temporary file left"
    resumed = run(cap_input(), _reference_guidance(), config, checkpoint_path=checkpoint, resume=True)
    assert torch.equal(resumed.mesh.vertices, straight.mesh.vertices)
    assert torch.equal(resumed.mesh.faces, straight.mesh.faces)


def test_nothing_editable_is_refused():
    edit_input = cap_input(cap=2.0)
    with pytest.raises(OptimizationError, match="no editable vertex"):
        run(edit_input, None, tiny_config())


def test_the_neus_variance_takes_its_own_learning_rate():
    """`sdf_optim.variance_lr` reaches the optimizer's group of the NeuS variance and no other."""
    from magicclay.field.sdf import SDFField
    from magicclay.hybrid.loop import _optimised_state

    field_ = SDFField()
    config = tiny_config(sdf_optim={"variance_lr": 0.25})
    state = _optimised_state(cap_input().mesh, field_, config, torch.Generator().manual_seed(0))
    rates = {id(p): group["lr"] for group in state.optimizer.param_groups for p in group["params"]}
    assert rates.pop(id(field_.neus_theta)) == 0.25
    assert 0.25 not in rates.values() and len(rates) == sum(1 for p in field_.parameters() if p.requires_grad) - 1


def test_the_neus_variance_starts_where_the_settings_say():
    from magicclay.field.sdf import SDFNetwork
    from magicclay.hybrid.loop import edit_field, field_config

    config = tiny_config(sdf_optim={"neus_init_theta": 0.42})
    field_ = edit_field(SDFNetwork(field_config(config)), config, "cpu")
    assert field_.neus_theta.item() == pytest.approx(0.42)
    assert edit_field(SDFNetwork(field_config(tiny_config())), tiny_config(), "cpu").neus_theta.item() == pytest.approx(0.3)


def test_an_edit_starts_at_rest_and_remeshes_only_what_it_moved():
    """At iteration 0 the Laplacian term is zero (its target is the input's own Laplacian); a
    ROAR round holds every input vertex farther than `still_rings` rings from one that moved
    at least `still_length` or that the edit added."""
    from magicclay.field.sdf import SDFField
    from magicclay.hybrid.losses import laplacian
    from magicclay.hybrid.loop import START_POSITION, _optimised_state, laplacian_target, still_vertices
    from magicclay.mesh.adjacency import build_adjacency, ring_distance, uniform_laplacian
    from magicclay.mesh.roar import RoarConfig

    state = _optimised_state(cap_input().mesh, SDFField(), tiny_config(), torch.Generator().manual_seed(0))
    mesh = state.mesh
    edges = build_adjacency(mesh.faces, mesh.num_vertices).edges
    assert torch.equal(mesh.vertex_attrs[START_POSITION], mesh.vertices)
    at_rest = laplacian_target(mesh, RoarConfig(still_length=0.01, still_rings=1), edges)
    assert float(laplacian(mesh.vertices, edges, ~mesh.frozen, at_rest)) == 0.0
    assert float(laplacian(mesh.vertices, edges, ~mesh.frozen)) > 0.0, "the cap is curved: the authors' term pulls"
    editable = torch.nonzero(~mesh.frozen).squeeze(1)
    offsets = torch.zeros_like(mesh.vertices)
    offsets[editable[0]] = torch.tensor([0.0, 0.02, 0.0])
    offsets[editable[1]] = torch.tensor([0.0, 0.005, 0.0])
    moved = mesh.with_vertices(mesh.vertices + offsets)
    moved.vertex_attrs["source_index"][editable[-1]] = -1
    still = still_vertices(moved, RoarConfig(still_length=0.01, still_rings=1))
    moving = offsets.norm(dim=1) >= 0.01
    moving[editable[-1]] = True
    assert torch.equal(still, ~mesh.frozen & (ring_distance(edges, moving, 1) > 1))
    assert not still[editable[0]] and not still[editable[-1]] and bool(still.any())
    assert not still_vertices(moved, RoarConfig()).any(), "no still length, nothing held"
    target, own = laplacian_target(moved, RoarConfig(still_length=0.01, still_rings=1), edges), uniform_laplacian(mesh.vertices, edges)
    assert torch.equal(target[still], own[still]), "held: the input's own"
    assert not target[~still].any(), "moving or near it: the authors' zero"


def test_only_a_coarse_input_holds_its_still_vertices():
    """`run_roar_config` sets the still length on a region whose median edge is at least
    `roar.still_min_edge` (in the frame), and 0 on a finer one: nothing held, the authors' term."""
    from magicclay.hybrid.loop import laplacian_target, run_roar_config

    mesh = cap_input().mesh
    fine = run_roar_config(tiny_config(roar={"still_min_edge": 10.0}), mesh)
    coarse = run_roar_config(tiny_config(roar={"still_min_edge": 0.0}), mesh)
    assert fine.still_length == 0.0 and coarse.still_length > 0.0
    assert laplacian_target(mesh, fine, mesh.faces[:, :2]) is None


def test_a_held_round_leaves_still_vertices_no_pull_where_their_neighbours_changed():
    """A held round may collapse onto a still vertex or flip next to it; its Laplacian target is
    then that of its new neighbours at their start, so where they have not moved it feels none."""
    from dataclasses import replace

    from magicclay.hybrid.loop import START_POSITION, _remeshed, laplacian_target, still_vertices
    from magicclay.mesh.adjacency import build_adjacency, uniform_laplacian
    from magicclay.mesh.roar import RoarConfig
    from tests.mesh.helpers import icosphere, sphere_value, with_grad

    mesh = icosphere(4)
    mesh = replace(mesh, vertex_attrs={**mesh.vertex_attrs, START_POSITION: mesh.vertices.clone()})
    pole = (mesh.vertices - torch.tensor([0.0, 0.0, 1.0])).norm(dim=1)
    mesh = mesh.with_vertices(mesh.vertices * (1.0 + 0.3 * (0.5 - pole).clamp(min=0.0))[:, None])
    roar = RoarConfig(still_length=0.01, still_rings=1, split_threshold=0.0, collapse_threshold=0.05,
                      collapse_max_face_score=10.0, min_edge_length=0.05)
    before = build_adjacency(mesh.faces, mesh.num_vertices).edges
    out = _remeshed(mesh, with_grad(sphere_value(radius=1.0)), roar)
    edges = build_adjacency(out.faces, out.num_vertices).edges
    still = still_vertices(out, roar, edges)
    at_start = (out.vertices == out.vertex_attrs[START_POSITION]).all(dim=1)
    moved_neighbours = torch.zeros(out.num_vertices, dtype=torch.int64)
    for a, b in ((0, 1), (1, 0)):
        moved_neighbours.index_add_(0, edges[:, a], (~at_start[edges[:, b]]).long())
    ring_at_start = moved_neighbours == 0
    quiet = still & at_start
    error = (uniform_laplacian(out.vertices, edges) - laplacian_target(out, roar, edges)).norm(dim=1)
    assert bool(quiet.any()) and float(error[quiet & ring_at_start].max()) == 0.0
    source = out.vertex_attrs["source_index"]
    degree = lambda e, n: torch.bincount(e.reshape(-1), minlength=n)
    changed = still & (source >= 0) & (degree(edges, out.num_vertices) != degree(before, mesh.num_vertices)[source.clamp(min=0)])
    assert bool(changed.any()), "the round changed the neighbours of some still vertex"


def test_the_mesh_follows_what_the_sdf_changes_not_its_fit_error():
    """Each editable vertex is pulled onto the level set that passed through it when the mesh
    began to move: nothing pulls at the start, whatever the SDF's value there, and when the SDF
    grows by d every vertex is pulled out by d, through the mesh only."""
    from magicclay.field.sdf import SDFField, SphereSDF
    from magicclay.hybrid.loop import START_LEVEL, START_POSITION, level_offsets, with_start_levels
    from tests.field.test_volume import TINY_GRID

    mesh = cap_input().mesh
    mesh = replace(mesh, vertex_attrs={**mesh.vertex_attrs, START_POSITION: mesh.vertices.clone()})
    field = SDFField(TINY_GRID, bias=SphereSDF(0.49))
    mesh = with_start_levels(mesh, field)
    assert float(mesh.vertex_attrs[START_LEVEL][~mesh.frozen].mean()) > 0.005, "the start SDF misses the mesh"
    vertices = mesh.vertices.clone().requires_grad_(True)
    assert float(level_offsets(mesh, vertices, field).detach().abs().max()) < 1e-6
    field.bias = SphereSDF(0.51)
    offsets = level_offsets(mesh, vertices, field)
    assert torch.allclose(offsets, torch.full_like(offsets, -0.02), atol=1e-5)
    offsets.square().mean().backward()
    outward = (-vertices.grad * torch.nn.functional.normalize(mesh.vertices, dim=1)).sum(dim=1)
    assert bool((outward[~mesh.frozen] > 0).all()) and not vertices.grad[mesh.frozen].any()
    assert all(p.grad is None for p in field.parameters()), "the SDF is not pulled toward the mesh"


def test_only_a_fine_input_follows_the_start_levels():
    """With `loss.level_mesh_from_sdf` set (it is off by default), the loop records the start
    levels at its first mesh step and pulls toward them on a fine input; a coarse one keeps its
    facets by the ROAR holds instead. The written mesh carries neither of the loop's own
    columns."""
    from magicclay.hybrid.loop import START_LEVEL, START_POSITION

    for weight, still_min_edge, follows in ((10.0, 10.0, True), (10.0, 0.0, False), (0.0, 10.0, False)):
        history = LossHistory()
        config = tiny_config(roar={"still_min_edge": still_min_edge}, loss={"level_mesh_from_sdf": weight})
        result = run(cap_input(), _reference_guidance(), config, [history])
        assert ("level_mesh" in history.terms) == follows
        assert START_LEVEL not in result.mesh.vertex_attrs and START_POSITION not in result.mesh.vertex_attrs
