"""SDS building blocks checked against their formulas, without any model."""

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from magicclay.errors import InputError
from magicclay.guidance.score_distillation import (
    BACK,
    FRONT,
    OVERHEAD,
    SIDE,
    classifier_free_guidance,
    epsilon_from_prediction,
    max_step_fraction,
    sds_target_loss,
    sds_weight,
    timestep_bounds,
    view_indices,
)
from magicclay.settings import HIGH_RES, LOW_RES_SDF, SDSConfig, sds_config

TRAIN_STEPS = 1000


def test_weightings_match_their_formulas():
    alphas = torch.linspace(0.01, 0.99, 7, dtype=torch.float64)
    torch.testing.assert_close(sds_weight(alphas, "sds"), alphas**0.5 * (1 - alphas))
    torch.testing.assert_close(sds_weight(alphas, "fantasia3d"), alphas**0.5 * (1 - alphas))
    torch.testing.assert_close(sds_weight(alphas, "dreamfusion"), 1 - alphas)
    torch.testing.assert_close(sds_weight(alphas, "uniform"), torch.ones_like(alphas))
    with pytest.raises(InputError):
        sds_weight(alphas, "bogus")
    with pytest.raises(InputError):
        SDSConfig(weighting="bogus")


@settings(max_examples=25, deadline=None)
@given(scale=st.floats(-10, 200), seed=st.integers(0, 2**16))
def test_classifier_free_guidance_is_the_affine_combination(scale, seed):
    generator = torch.Generator().manual_seed(seed)
    uncond, cond = torch.randn(2, 2, 4, 3, 3, generator=generator, dtype=torch.float64)
    combined = classifier_free_guidance(uncond, cond, scale)
    torch.testing.assert_close(combined, (1 - scale) * uncond + scale * cond)
    torch.testing.assert_close(classifier_free_guidance(uncond, cond, 1.0), cond)
    torch.testing.assert_close(classifier_free_guidance(uncond, cond, 0.0), uncond)


@pytest.mark.parametrize("batch", [1, 3])
def test_target_trick_gradient_is_g_over_batch(batch):
    x0 = torch.randn(batch, 4, 5, 5, dtype=torch.float64, requires_grad=True)
    gradient = torch.randn(batch, 4, 5, 5, dtype=torch.float64)
    loss = sds_target_loss(x0, gradient)
    loss.backward()
    torch.testing.assert_close(x0.grad, gradient / batch)
    torch.testing.assert_close(loss.detach(), 0.5 * gradient.square().sum() / batch)


def test_max_timestep_anneals_linearly_then_holds():
    assert max_step_fraction(HIGH_RES, 0) == pytest.approx(0.98)
    assert max_step_fraction(HIGH_RES, 2500) == pytest.approx(0.74)
    assert max_step_fraction(HIGH_RES, 5000) == pytest.approx(0.5)
    assert max_step_fraction(HIGH_RES, 9000) == pytest.approx(0.5)
    assert timestep_bounds(HIGH_RES, 0, TRAIN_STEPS) == (20, 980)
    assert timestep_bounds(HIGH_RES, 5000, TRAIN_STEPS) == (20, 500)
    assert timestep_bounds(LOW_RES_SDF, 0, TRAIN_STEPS) == (20, 500)
    assert timestep_bounds(HIGH_RES, 500, TRAIN_STEPS) == (20, 932)  # not floored to 931
    with pytest.raises(InputError):
        SDSConfig(min_step_fraction=0.6, max_step_fraction=0.5)
    assert sds_config({"guidance_scale": 7.5}).guidance_scale == 7.5
    with pytest.raises(InputError, match="guidance_sclae"):
        sds_config({"guidance_sclae": 7.5})


def test_v_prediction_is_converted_back_to_the_true_noise():
    from diffusers import DDPMScheduler

    scheduler = DDPMScheduler(prediction_type="v_prediction")
    generator = torch.Generator().manual_seed(1)
    x0, noise = torch.randn(2, 2, 4, 6, 6, generator=generator)
    timesteps = torch.tensor([30, 900])
    noisy = scheduler.add_noise(x0, noise, timesteps)
    velocity = scheduler.get_velocity(x0, noise, timesteps)
    alphas = scheduler.alphas_cumprod[timesteps]
    torch.testing.assert_close(epsilon_from_prediction(velocity, noisy, alphas, "v_prediction"), noise)
    assert epsilon_from_prediction(noise, noisy, alphas, "epsilon") is noise
    with pytest.raises(InputError):
        epsilon_from_prediction(noise, noisy, alphas, "sample")


def test_view_directions_from_camera_angles():
    degrees = torch.tensor
    elevation = torch.deg2rad(degrees([0.0, 10.0, 0.0, 0.0, 0.0, 75.0, 30.0, 0.0]))
    azimuth = torch.deg2rad(degrees([0.0, 40.0, 90.0, 180.0, -170.0, 180.0, 330.0, 135.0]))
    expected = [FRONT, FRONT, SIDE, BACK, BACK, OVERHEAD, FRONT, BACK]
    assert view_indices(elevation, azimuth, LOW_RES_SDF).tolist() == expected
    turned = SDSConfig(front_azimuth_deg=180.0)
    assert view_indices(elevation[:4], azimuth[:4] + math.pi, turned).tolist() == expected[:4]
