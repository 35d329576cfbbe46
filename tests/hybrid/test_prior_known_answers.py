"""Known answers of a prompt edit through the bundled shape prior, on Spot's head (Spot is not in
the prior's training data): "a horn on top" grows a protrusion, "flat top" flattens the head,
and swapping the two prompts swaps which figure moves. The edits are those of
pipelines/experiments/prior_known_answers.py (docs/experiments.md has the whole table, "spiky"
and the empty prompt included)."""

from __future__ import annotations

import importlib.util

import pytest

from tests.conftest import REPO_ROOT

pytestmark = pytest.mark.slow

ITERATIONS = 200  # the demo's draft length
# The bounds, as fractions of the selection's radius.
MIN_HORN_OUTWARD = 0.4
MAX_FLAT_OUTWARD = 0.1


def _experiment():
    path = REPO_ROOT / "pipelines" / "experiments" / "prior_known_answers.py"
    spec = importlib.util.spec_from_file_location("prior_known_answers", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def figures(tmp_path_factory):
    experiment = _experiment()
    out = tmp_path_factory.mktemp("known_answers")
    return {prompt: experiment.run_prompt(prompt, out, ITERATIONS, seed=0) for prompt in ("a horn on top", "flat top")}


def test_a_horn_on_top_grows_a_protrusion(figures):
    assert figures["a horn on top"]["max_outward_ratio"] >= MIN_HORN_OUTWARD


def test_flat_top_flattens_the_head(figures):
    flat = figures["flat top"]
    assert flat["max_outward_ratio"] <= MAX_FLAT_OUTWARD
    assert flat["mean_curvature_after"] < flat["mean_curvature_before"]


def test_swapping_the_prompts_swaps_which_figure_moves(figures):
    horn, flat = figures["a horn on top"], figures["flat top"]
    assert horn["max_outward_ratio"] > flat["max_outward_ratio"]
    flattening = {name: f["mean_curvature_before"] - f["mean_curvature_after"] for name, f in (("horn", horn), ("flat", flat))}
    assert flattening["flat"] > flattening["horn"]
