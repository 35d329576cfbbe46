"""The bundled shape prior: read by the ordinary loader, and known answers of the SDS machinery
on it (the gradient's sign, the text conditioning, the guidance scale, determinism)."""

import math

import pytest
import torch
import trimesh

from magicclay.guidance.score_distillation import (
    SHAPE_PRIOR, SDSGuidance, load_diffusion_model, normal_images, sds_weight,
)
from magicclay.settings import LOW_RES_SDF, SDSConfig
from magicclay.guidance.shape_prior import bundled_prior, concepts, default_notice
from magicclay.render.camera import orbit_cameras
from magicclay.render.mesh_renderer import render_mesh

MAX_BUNDLE_BYTES = 30 * 2**20  # the bound on what ships in the package
RENDER_RESOLUTION = 64
BALL_RADIUS = 0.5
HORN = dict(radius=0.12, height=0.35)
# The SDS range of the low-resolution term (2-50% of the steps), spread over a batch.
TIMESTEPS = (60, 180, 300, 420)
DRAWS = 16  # noise draws per timestep of the classifier test
MASK_BLUR = 4  # render rows one 32² model pixel reaches (a 64² → 32² antialiased resize)


@pytest.fixture(scope="module")
def prior():
    return load_diffusion_model(bundled_prior(), "cpu", LOW_RES_SDF)


def ball(top: str) -> tuple[torch.Tensor, torch.Tensor]:
    """A ball of BALL_RADIUS with a horn on its top ("horn"), cut flat ("flat") or as it is ("round")."""
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=BALL_RADIUS)
    if top == "horn":
        cone = trimesh.creation.cone(radius=HORN["radius"], height=HORN["height"] + 0.05, sections=16)
        cone.apply_transform(trimesh.geometry.align_vectors([0, 0, 1], [0, 1, 0]))
        cone.apply_translation([0.0, BALL_RADIUS - 0.05, 0.0])
        sphere = trimesh.util.concatenate([sphere, cone])
    elif top == "flat":
        sphere.vertices[:, 1] = sphere.vertices[:, 1].clip(max=0.5 * BALL_RADIUS)
    return torch.tensor(sphere.vertices, dtype=torch.float32), torch.tensor(sphere.faces)


def side_cameras(count: int):
    azimuth = torch.arange(count, dtype=torch.float32) * (2 * math.pi / count)
    return orbit_cameras(elevation=torch.full((count,), math.radians(15.0)), azimuth=azimuth, distance=2.2,
                         fov_y=math.radians(50.0))


def prior_images(top: str, count: int = len(TIMESTEPS)) -> torch.Tensor:
    cameras = side_cameras(count)
    with torch.no_grad():
        return normal_images(render_mesh(*ball(top), cameras, RENDER_RESOLUTION), cameras, 32)


def test_bundled_prior_is_an_ordinary_small_diffusers_folder(prior):
    folder = bundled_prior()
    size = sum(path.stat().st_size for path in folder.rglob("*") if path.is_file())
    assert size <= MAX_BUNDLE_BYTES
    assert prior.backbone == SHAPE_PRIOR and prior.vae is None
    assert not list(folder.rglob("*.bin")), "safetensors only"
    assert f"knows {len(concepts())} concepts" in default_notice() and len(concepts()) > 0


def test_loading_draws_no_progress_bar(capfd):
    """A farm log gets no progress bars from transformers, and the host's setting is kept."""
    from transformers.utils import logging as transformers_logging

    load_diffusion_model(bundled_prior(), "cpu", LOW_RES_SDF)
    assert "Loading weights" not in capfd.readouterr().err
    assert transformers_logging.is_progress_bar_enabled()


def denoising_loss(guidance: SDSGuidance, x0, timesteps, noise, embeddings) -> torch.Tensor:
    """Σ ½ w(t)‖ε̂(x_t) − ε‖²: the loss whose gradient SDS approximates by dropping the UNet's Jacobian."""
    noisy = guidance.model.scheduler.add_noise(x0, noise, timesteps)
    eps_uncond, eps_cond = guidance.predict_noise(noisy, timesteps, embeddings)
    eps_hat = eps_uncond + guidance.config.guidance_scale * (eps_cond - eps_uncond)
    weight = sds_weight(guidance.alphas_cumprod[timesteps], guidance.config.weighting).view(-1, 1, 1, 1)
    return 0.5 * (weight * (eps_hat - noise).square()).sum()


def test_sds_gradient_points_up_the_denoising_loss(prior):
    """A finite difference of the denoising loss along the SDS gradient is positive, so a step
    against it (what the optimiser takes) lowers the loss; with the sign flipped it would rise."""
    guidance = SDSGuidance(prior, "a horn on top", SDSConfig(guidance_scale=1.0), seed=0)
    x0 = prior_images("round")
    timesteps = torch.tensor(TIMESTEPS)
    noise = torch.randn(x0.shape, generator=torch.Generator().manual_seed(1))
    embeddings = guidance.text_embeddings(None, len(x0))
    gradient = guidance.sds_gradient(x0, timesteps, noise, embeddings)
    step = 1e-2 * float(x0.norm()) * gradient / gradient.norm()
    before = denoising_loss(guidance, x0, timesteps, noise, embeddings)
    ahead = denoising_loss(guidance, x0 + step, timesteps, noise, embeddings)
    back = denoising_loss(guidance, x0 - step, timesteps, noise, embeddings)
    assert ahead > before > back


def conditional_error(prior, images: torch.Tensor, prompt: str) -> float:
    """Mean ‖ε_c − ε‖² of the prior's noise estimate under `prompt`, over TIMESTEPS and DRAWS noises."""
    guidance = SDSGuidance(prior, prompt, seed=0)
    generator = torch.Generator().manual_seed(2)
    states = guidance.plain_embedding
    embeddings = states.expand(2 * len(images), -1, -1)
    total = 0.0
    for _ in range(DRAWS):
        noise = torch.randn(images.shape, generator=generator)
        timesteps = torch.tensor(TIMESTEPS)
        noisy = guidance.model.scheduler.add_noise(images, noise, timesteps)
        _, eps_cond = guidance.predict_noise(noisy, timesteps, embeddings)
        total += float((eps_cond - noise).square().mean())
    return total / DRAWS


def test_prompts_denoise_their_own_shapes_best(prior):
    """The text conditioning: a horned ball is denoised better under "a horn on top" than under
    "flat top", and a flat-topped one the other way round (Spot-free shapes of the training kind)."""
    horned, flat = prior_images("horn"), prior_images("flat")
    assert conditional_error(prior, horned, "a horn on top") < conditional_error(prior, horned, "flat top")
    assert conditional_error(prior, flat, "flat top") < conditional_error(prior, flat, "a horn on top")


def test_guidance_scale_adds_the_conditional_direction(prior):
    """g(s) = g(0) + s·w(t)(ε_c − ε_u) exactly, from the real model's calls."""
    x0 = prior_images("round")
    timesteps, noise = torch.tensor(TIMESTEPS), torch.randn(x0.shape, generator=torch.Generator().manual_seed(3))
    gradients = {}
    for scale in (0.0, 1.0, 30.0):
        guidance = SDSGuidance(prior, "a horn on top", SDSConfig(guidance_scale=scale), seed=0)
        gradients[scale] = guidance.sds_gradient(x0, timesteps, noise, guidance.text_embeddings(None, len(x0)))
    direction = gradients[1.0] - gradients[0.0]
    assert direction.abs().max() > 0
    torch.testing.assert_close(gradients[30.0], gradients[0.0] + 30.0 * direction, rtol=1e-4, atol=1e-5)


def test_same_seed_same_gradient(prior):
    cameras = side_cameras(2)
    renders = render_mesh(*ball("round"), cameras, RENDER_RESOLUTION)
    grads = []
    for seed in (5, 5, 6):
        normal = renders["normal"].detach().clone().requires_grad_(True)
        guidance = SDSGuidance(prior, "spiky", seed=seed)
        guidance.loss({"normal": normal, "opacity": renders["opacity"].detach()}, cameras, step=0).loss.backward()
        grads.append(normal.grad)
    assert torch.equal(grads[0], grads[1])
    assert not torch.equal(grads[0], grads[2])



def test_guidance_mask_confines_the_pull(prior):
    """renders["guidance_mask"]: no gradient reaches the pixels it zeros (the image's top half;
    the model input's antialiased resize spreads a pixel over MASK_BLUR render rows), none is
    changed beyond them, and an all-ones mask changes nothing."""
    cameras = side_cameras(2)
    renders = render_mesh(*ball("round"), cameras, RENDER_RESOLUTION)
    top = torch.ones(2, RENDER_RESOLUTION, RENDER_RESOLUTION, 1)
    top[:, : RENDER_RESOLUTION // 2] = 0.0
    grads = {}
    for name, mask in (("none", None), ("ones", torch.ones_like(top)), ("top", top)):
        normal = renders["normal"].detach().clone().requires_grad_(True)
        images = {"normal": normal, "opacity": renders["opacity"].detach()}
        if mask is not None:
            images["guidance_mask"] = mask
        SDSGuidance(prior, "a horn on top", seed=0).loss(images, cameras, step=0).loss.backward()
        grads[name] = normal.grad
    assert torch.equal(grads["none"], grads["ones"])
    half = RENDER_RESOLUTION // 2
    assert grads["top"][:, : half - MASK_BLUR].abs().max() == 0
    assert grads["top"][:, half + MASK_BLUR:].abs().max() > 0
    torch.testing.assert_close(grads["top"][:, half + MASK_BLUR:], grads["none"][:, half + MASK_BLUR:])
