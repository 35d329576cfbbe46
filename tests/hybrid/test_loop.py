"""The hybrid loop on a tiny input: frozen data exact, deterministic, resumable."""

from __future__ import annotations

import os
import signal

import pytest
import torch

from magicclay.errors import Interrupted, OptimizationError
from magicclay.hybrid.events import LossHistory
from magicclay.hybrid.loop import run
from magicclay.mesh.weld import edge_statistics
from tests.hybrid.helpers import cap_input, tiny_config


def _reference_guidance():
    from magicclay.guidance.reference import ReferenceGuidance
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


def test_same_seed_same_result():
    a = run(cap_input(), _reference_guidance(), tiny_config())
    b = run(cap_input(), _reference_guidance(), tiny_config())
    assert torch.equal(a.mesh.vertices, b.mesh.vertices) and torch.equal(a.mesh.faces, b.mesh.faces)


def test_interrupt_then_resume_matches_uninterrupted(tmp_path):
    config = tiny_config(schedule={"checkpoint_every": 2})
    straight = run(cap_input(), _reference_guidance(), config)
    checkpoint = tmp_path / "run.pt"

    def interrupt_after_three(event):
        if event.iteration == 3:
            os.kill(os.getpid(), signal.SIGTERM)

    with pytest.raises(Interrupted):
        run(cap_input(), _reference_guidance(), config, [interrupt_after_three], checkpoint_path=checkpoint)
    assert checkpoint.exists()
    resumed = run(cap_input(), _reference_guidance(), config, checkpoint_path=checkpoint, resume=True)
    assert torch.equal(resumed.mesh.vertices, straight.mesh.vertices)
    assert torch.equal(resumed.mesh.faces, straight.mesh.faces)


def test_nothing_editable_is_refused():
    edit_input = cap_input(cap=2.0)
    with pytest.raises(OptimizationError, match="no editable vertex"):
        run(edit_input, None, tiny_config())
