"""A picture of what a shape prior has learnt: images sampled from it for each of its concepts
(DDIM, classifier-free guidance), drawn as normal maps (rgb = normal · 0.5 + 0.5, black where
the opacity is low), one row per concept.

    python pipelines/prior/samples.py --model magicclay/data/shape_prior --out docs/images/shape-prior-samples.png
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from magicclay.guidance.score_distillation import embed_prompt, load_diffusion_model
from magicclay.settings import LOW_RES_SDF
from magicclay.guidance.shape_prior import concepts
from magicclay.preview import write_png

SAMPLE_STEPS = 50
GUIDANCE_SCALE = 5.0
PER_CONCEPT = 6
CELL = 64  # pixels per sample in the picture


@torch.no_grad()
def sample(model, prompt: str, count: int, generator: torch.Generator, start: torch.Tensor | None = None,
           strength: float = 1.0, guidance_scale: float = GUIDANCE_SCALE) -> torch.Tensor:
    """(count, 4, 32, 32) images sampled under `prompt`: from noise, or (SDEdit) from `start`
    (count, 4, 32, 32) noised to `strength` (a fraction of the schedule) and denoised from there."""
    from diffusers import DDIMScheduler

    scheduler = DDIMScheduler.from_config(model.scheduler.config)
    scheduler.set_timesteps(SAMPLE_STEPS)
    timesteps = [t for t in scheduler.timesteps if t <= strength * scheduler.config.num_train_timesteps]
    embeddings = embed_prompt(model, prompt)
    states = torch.cat([embeddings.uncond.expand(count, -1, -1), embeddings.plain.expand(count, -1, -1)])
    size = model.unet.config.sample_size
    x = torch.randn((count, model.unet.config.in_channels, size, size), generator=generator)
    if start is not None:
        x = scheduler.add_noise(start, x, timesteps[0].reshape(1))
    for t in timesteps:
        eps_uncond, eps_cond = model.unet(torch.cat([x, x]), t, encoder_hidden_states=states).sample.chunk(2)
        x = scheduler.step(eps_uncond + guidance_scale * (eps_cond - eps_uncond), t, x).prev_sample
    return x


def picture(rows: list[torch.Tensor], cell: int = CELL) -> np.ndarray:
    cells = []
    for images in rows:
        opacity = ((images[:, 3:] + 1) / 2).clamp(0, 1)
        rgb = ((images[:, :3] * 0.5 + 0.5).clamp(0, 1) * opacity).permute(0, 2, 3, 1)
        rgb = torch.nn.functional.interpolate(rgb.permute(0, 3, 1, 2), size=(cell, cell), mode="nearest").permute(0, 2, 3, 1)
        cells.append(torch.cat(list(rgb), dim=1))
    return torch.cat(cells, dim=0).numpy().astype(np.float32)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, required=True)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    model = load_diffusion_model(args.model, "cpu", LOW_RES_SDF)
    generator = torch.Generator().manual_seed(args.seed)
    rows = [sample(model, concept, PER_CONCEPT, generator) for concept in concepts(args.model)]
    write_png(args.out, picture(rows))
    print(f"wrote {args.out}: {len(rows)} concepts × {PER_CONCEPT} samples")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
