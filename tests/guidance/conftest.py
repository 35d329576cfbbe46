"""Tiny diffusers folders, written once per test session."""

import pytest

from tests.guidance.tiny_models import write_tiny_deepfloyd_if, write_tiny_stable_diffusion


@pytest.fixture(scope="session")
def tiny_sd(tmp_path_factory):
    return write_tiny_stable_diffusion(tmp_path_factory.mktemp("tiny_sd"))


@pytest.fixture(scope="session")
def tiny_if(tmp_path_factory):
    return write_tiny_deepfloyd_if(tmp_path_factory.mktemp("tiny_if"))


@pytest.fixture(scope="session")
def sd_model(tiny_sd):
    from magicclay.guidance.score_distillation import load_diffusion_model
    from magicclay.settings import LOW_RES_SDF

    return load_diffusion_model(tiny_sd, "cpu", LOW_RES_SDF)


@pytest.fixture(scope="session")
def if_model(tiny_if):
    from magicclay.guidance.score_distillation import load_diffusion_model
    from magicclay.settings import LOW_RES_SDF

    return load_diffusion_model(tiny_if, "cpu", LOW_RES_SDF)
