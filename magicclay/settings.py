"""Settings that the hybrid loop's `EditConfig` and the guidance it drives share: `SDSConfig`, every
score-distillation hyper-parameter, and the authors' two SDS terms. It sits below both, so the loop
can hold the guidance's settings and the guidance never imports the loop."""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

from magicclay.errors import InputError

WEIGHTINGS = ("sds", "fantasia3d", "dreamfusion", "uniform")
LATENT_MODES = ("vae", "rgb_as_latents")
# torch's names of the dtypes a model may run in (`magicclay.guidance.score_distillation.DTYPES`).
DTYPE_NAMES = ("float32", "float16", "bfloat16")
ATTENTIONS = ("sdpa", "sliced")


@dataclass(frozen=True)
class SDSConfig:
    """Every SDS hyper-parameter. Defaults are the authors' low-res SDF term (docs/hyperparameters.md).

    Timesteps are fractions of the model's training steps: t is drawn uniformly from
    [min_step_fraction, max(step)] where max(step) goes linearly from max_step_fraction at
    `anneal_start_step` to max_step_fraction_end at `anneal_end_step`.
    `weighting`: "sds"/"fantasia3d" w = √ᾱ(1−ᾱ) (threestudio calls it "fantasia3d"),
    "dreamfusion" w = 1−ᾱ (σ_t², the DreamFusion paper), "uniform" w = 1.
    `grad_clip`: elementwise clamp of g to [−grad_clip, grad_clip] (None: off).
    `latent_mode` (Stable Diffusion): "vae" encodes renders["rgb"] resized to
    `encode_resolution` (None: the model's native size, 512 for SD 1.5); "rgb_as_latents"
    bilinearly resizes renders["latent"] (B,H,W,4) straight to the latent size (64² for SD
    1.5), skipping the encoder. DeepFloyd IF always works on rgb resized to 64².
    View-dependent prompts append ", {front|side|back|overhead} view"; azimuth
    `front_azimuth_deg` faces the front of the object.
    How the model runs (read from the settings the model is loaded with, `[sds_low]` in an
    edit): `dtype` "auto" (float16 on CUDA, float32 on a CPU), "float32", "float16" (CUDA
    only) or "bfloat16"; `attention` "sdpa" (torch's fused attention) or "sliced" (one head
    slice at a time: lower peak memory, slower); `compile_unet` runs the UNet through
    torch.compile (a first call that compiles, faster calls after); `vae_checkpointing`
    recomputes the VAE encoder's activations in the backward pass instead of keeping them
    (the encoder runs at 512² with gradients: most of an SD step's memory).
    """

    guidance_scale: float = 100.0
    min_step_fraction: float = 0.02
    max_step_fraction: float = 0.5
    max_step_fraction_end: float = 0.5
    anneal_start_step: int = 0
    anneal_end_step: int = 5000
    weighting: str = "sds"
    grad_clip: float | None = None
    latent_mode: str = "vae"
    encode_resolution: int | None = None
    negative_prompt: str = ""
    view_dependent_prompt: bool = True
    front_azimuth_deg: float = 0.0
    front_half_width_deg: float = 45.0
    back_half_width_deg: float = 45.0
    overhead_elevation_deg: float = 60.0
    dtype: str = "auto"
    attention: str = "sdpa"
    compile_unet: bool = False
    vae_checkpointing: bool = False

    def __post_init__(self):
        if self.weighting not in WEIGHTINGS:
            raise InputError(f"SDS weighting {self.weighting!r} not in {WEIGHTINGS}")
        if self.latent_mode not in LATENT_MODES:
            raise InputError(f"SDS latent_mode {self.latent_mode!r} not in {LATENT_MODES}")
        if self.dtype not in ("auto", *DTYPE_NAMES):
            raise InputError(f"SDS dtype {self.dtype!r} not in {('auto', *DTYPE_NAMES)}")
        if self.attention not in ATTENTIONS:
            raise InputError(f"SDS attention {self.attention!r} not in {ATTENTIONS}")
        fractions = (self.min_step_fraction, self.max_step_fraction, self.max_step_fraction_end)
        if not all(0.0 <= f <= 1.0 for f in fractions) or self.min_step_fraction > min(fractions[1:]):
            raise InputError(f"SDS timestep fractions must satisfy 0 <= min <= max <= 1: {fractions}")


# The authors' two guidance terms (docs/hyperparameters.md): SDS on the 128² SDF render, and on the 512²
# mesh-guided render with the max timestep annealed from 0.98 to 0.5 by step 5000.
LOW_RES_SDF = SDSConfig()
HIGH_RES = SDSConfig(guidance_scale=7.5, max_step_fraction=0.98, max_step_fraction_end=0.5)


def sds_config(overrides: dict[str, Any], base: SDSConfig = LOW_RES_SDF) -> SDSConfig:
    """`base` with `overrides` (e.g. a TOML table) applied; unknown keys raise InputError."""
    try:
        return replace(base, **overrides)
    except TypeError as error:
        raise InputError(f"SDS config: {error}") from None
