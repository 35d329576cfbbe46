"""Known answers of prompt edits through the bundled shape prior, on the prior's own kind of
shape: `generate` from a sphere toward "a ball with a horn on top" grows a protrusion on its
top, toward "a ball with a flat top" brings its top down, and swapping the two prompts swaps
which figure moves. The edits are those of pipelines/experiments/prior_known_answers.py
--sphere. docs/experiments.md has the whole table and what does not hold: the flat top's cap
curvature does not drop (its rim is sharp), "spiky" makes lumps, and on Spot's head none of
these answers holds yet."""

from __future__ import annotations

import importlib.util

import pytest

from tests.conftest import REPO_ROOT

pytestmark = pytest.mark.slow

ITERATIONS = 200  # the demo's draft length
# The bounds, as fractions of the shape's radius.
MIN_HORN_PROTRUSION = 0.4
MAX_FLAT_PROTRUSION = 0.1
HORN, FLAT = "a ball with a horn on top", "a ball with a flat top"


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
    return {prompt: experiment.run_sphere(prompt, out, ITERATIONS, seed=0) for prompt in (HORN, FLAT)}


def test_a_horn_on_top_grows_a_protrusion(figures):
    assert figures[HORN]["top_protrusion"] >= MIN_HORN_PROTRUSION


def test_a_flat_top_grows_no_protrusion(figures):
    assert figures[FLAT]["top_protrusion"] <= MAX_FLAT_PROTRUSION


def test_swapping_the_prompts_swaps_which_figure_moves(figures):
    assert figures[HORN]["top_protrusion"] > MIN_HORN_PROTRUSION > MAX_FLAT_PROTRUSION >= figures[FLAT]["top_protrusion"]
