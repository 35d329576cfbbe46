"""Reference guidance: multi-view L2 toward renders of a target shape.

No diffusion model: the loss pulls the renders toward `target_fn(cameras, resolution)`,
which the caller implements with whatever renderer it likes (the hybrid loop renders a
target mesh). Optional Gaussian pixel noise on the targets reproduces the paper's
noise-robustness experiment; the noise is a fixed function of (seed, view, channel), so a
view seen again gets the same corrupted target, as with a fixed noisy photograph.
"""

from __future__ import annotations

import hashlib
from typing import TYPE_CHECKING, Any, Callable

import torch
import torch.nn.functional as F
from torch import Tensor

from magicclay.errors import InputError
from magicclay.guidance.protocol import GuidanceOutput

if TYPE_CHECKING:
    from magicclay.render.camera import Cameras

DEFAULT_WEIGHTS = {"rgb": 1.0, "normal": 1.0, "opacity": 1.0}
DEFAULT_RESOLUTION = 128
# "mean": mean over every pixel and channel. "image_sum": summed over each image's channels and
# pixels, counted as GUIDED_IMAGE_PIXELS whatever the render's size, mean over the batch: the
# scale of the SDS target loss (0.5‖g‖²/B over 64² latents or pixels), so the two kinds of
# guidance weigh alike against the Eikonal, consistency and smoothing terms at every resolution
# (summed over the render's own pixels, a 128² render pulled four times as hard as a 64² one and
# roughened the seam).
MEAN, IMAGE_SUM = "mean", "image_sum"
# Stable Diffusion's latents and DeepFloyd IF's stage I are 64 × 64.
GUIDED_IMAGE_PIXELS = 64 * 64
REDUCTIONS = (MEAN, IMAGE_SUM)
# Views whose matrices agree to this many decimals share a noise pattern, so float
# round-off in re-created cameras does not change the target.
VIEW_KEY_DECIMALS = 4
SEED_BYTES = 8
SEED_MASK = (1 << 63) - 1  # torch.Generator seeds must fit in a signed 64-bit integer

TargetFn = Callable[["Cameras", int], dict[str, Tensor]]


def view_seeds(cameras: Cameras, seed: int, channel: str) -> list[int]:
    """One generator seed per camera, a stable hash of (seed, channel, view matrices)."""
    matrices = torch.cat([cameras.world_to_cam.flatten(1), cameras.projection.flatten(1)], dim=1)
    keys = torch.round(matrices.detach().double().cpu() * 10**VIEW_KEY_DECIMALS).to(torch.int64)
    seeds = []
    for row in keys.numpy():
        digest = hashlib.blake2b(row.tobytes(), digest_size=SEED_BYTES, key=f"{seed}:{channel}".encode())
        seeds.append(int.from_bytes(digest.digest(), "little") & SEED_MASK)
    return seeds


def view_noise(
    cameras: Cameras, shape: tuple[int, int, int], sigma: float, seed: int, channel: str
) -> Tensor:
    """Gaussian noise N(0, sigma²) of shape (B, H, W, C), float32 on the cameras' device.

    Each view's noise depends only on (seed, channel, that view's matrices): not on its
    position in the batch, the other views, or the device (drawn on the CPU).
    """
    noise = []
    for view_seed in view_seeds(cameras, seed, channel):
        generator = torch.Generator().manual_seed(view_seed)
        noise.append(torch.randn(shape, generator=generator))
    return (sigma * torch.stack(noise)).to(cameras.device)


class ReferenceGuidance:
    """Weighted L2 between renders and target renders of the same cameras.

    loss = Σ_k weights[k] · mean((renders[k] − (target[k] + noise_k))²) over the channels
    k with a non-zero weight ("rgb", "normal", "opacity" or any other render key).
    `target_fn(cameras, resolution)` must return those keys as (B, H, W, C) tensors
    matching the renders, H = W = resolution; the targets never receive gradients.
    The last clean targets are kept: asked again for the same `Cameras` object at a
    resolution that divides theirs, it area-averages them instead of rendering (the loop asks
    for the high-resolution targets first).
    """

    name = "reference"

    def __init__(
        self,
        target_fn: TargetFn,
        weights: dict[str, float] | None = None,
        noise_sigma: float = 0.0,
        seed: int = 0,
        resolution_hint: int = DEFAULT_RESOLUTION,
        reduction: str = MEAN,
    ):
        if reduction not in REDUCTIONS:
            raise InputError(f"reference reduction {reduction!r} not in {REDUCTIONS}")
        self.reduction = reduction
        if noise_sigma < 0.0:
            raise InputError(f"reference noise_sigma must be >= 0, got {noise_sigma}")
        self.target_fn = target_fn
        weights = DEFAULT_WEIGHTS if weights is None else weights
        self.weights = {key: float(w) for key, w in weights.items() if w}
        if not self.weights:
            raise InputError("reference guidance needs at least one non-zero weight")
        self.noise_sigma = float(noise_sigma)
        self.seed = seed
        self.resolution_hint = resolution_hint
        self._last_clean: tuple[Cameras, int, dict[str, Tensor]] | None = None

    def describe(self) -> dict[str, Any]:
        return {
            "kind": self.name,
            "weights": dict(self.weights),
            "noise_sigma": self.noise_sigma,
            "seed": self.seed,
            "resolution_hint": self.resolution_hint,
            "reduction": self.reduction,
        }

    def state_dict(self) -> dict[str, Any]:
        return {}  # stateless: the noise is a pure function of the view

    def load_state_dict(self, state: dict[str, Any]) -> None:
        return None

    def targets(self, cameras: Cameras, resolution: int) -> dict[str, Tensor]:
        """Target renders for `cameras`, noise included, detached: key → (B, R, R, C)."""
        clean = self._clean_targets(cameras, resolution)
        targets = {}
        for key in self.weights:
            target = clean[key].detach()
            if self.noise_sigma > 0.0:
                noise = view_noise(cameras, tuple(target.shape[1:]), self.noise_sigma, self.seed, key)
                target = target + noise.to(target.dtype)
            targets[key] = target
        return targets

    def _clean_targets(self, cameras: Cameras, resolution: int) -> dict[str, Tensor]:
        last = self._last_clean
        if last is not None and last[0] is cameras and last[1] % resolution == 0:
            factor = last[1] // resolution
            if factor == 1:
                return last[2]
            return {key: F.avg_pool2d(image.permute(0, 3, 1, 2), factor).permute(0, 2, 3, 1)
                    for key, image in last[2].items()}
        with torch.no_grad():
            rendered = self.target_fn(cameras, resolution)
        missing = sorted(set(self.weights) - set(rendered))
        if missing:
            raise InputError(f"reference target renders lack {missing}")
        clean = {key: rendered[key].detach() for key in self.weights}
        self._last_clean = (cameras, resolution, clean)
        return clean

    def loss(self, renders: dict[str, Tensor], cameras: Cameras, step: int) -> GuidanceOutput:
        """Weighted L2 to the targets; `step` is unused (the target does not anneal)."""
        missing = sorted(set(self.weights) - set(renders))
        if missing:
            raise InputError(f"reference guidance needs renders {missing}")
        height, width = next(iter(renders[k] for k in self.weights)).shape[1:3]
        if height != width:
            raise ValueError(f"reference guidance expects square renders, got {height}x{width}")
        targets = self.targets(cameras, height)
        terms, total = {}, 0.0
        for key, weight in self.weights.items():
            squared = (renders[key] - targets[key].to(renders[key])).square()
            error = squared.mean() if self.reduction == MEAN else squared.mean() * GUIDED_IMAGE_PIXELS * squared.shape[-1]
            terms[f"reference_{key}"] = float(squared.detach().mean())
            total = total + weight * error
        terms["reference"] = float(total.detach())
        return GuidanceOutput(loss=total, terms=terms)
