"""What a shape prior makes of an edit's own views: the demo's Spot with its head selected, seen
through the region-framed edit's cameras (magicclay.hybrid.region, the prior's own framing),
noised part-way and denoised under each prompt (SDEdit: DDIM with classifier-free guidance).
SDS pulls the renders toward such pictures, so this shows where a prompt wants its part to grow
before an edit is run. Rows: the views, the demo's concept horn in the same views, then each
prompt at each strength.

With `--pixel-sds STEPS` the rows are instead what the edit's own SDS term (view-dependent
prompt, guidance scale, timesteps up to each strength) makes of the views in STEPS Adam steps
on their pixels, with the pixels that show a kept face held as the edit's guidance mask holds
them (a third row shows that mask, white where pixels may change). An edit has the same pull
but must reach it through the field and the mesh from ever-changing views, so this separates
what the prior asks for from what the 3D optimisation makes of it.

    python pipelines/prior/denoised_views.py --model magicclay/data/shape_prior --out denoised.png \\
        [--prompts "a horn on top" "flat top" ""] [--strengths 0.5 0.8] [--guidance-scale 7.5] [--pixel-sds 300]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from samples import picture, sample
from train import IMAGE_SIZE, RENDER_RESOLUTION, region_frame, region_views

from magicclay.demo import bundled_spot, head_faces, spot_with_horn
from magicclay.guidance.score_distillation import SDSGuidance, embed_prompt, load_diffusion_model
from magicclay.settings import LOW_RES_SDF, sds_config
from magicclay.hybrid.losses import downsample
from magicclay.hybrid.renders import kept_pixels
from magicclay.mesh.surface import SurfaceMesh, frozen_from_selection
from magicclay.preview import write_png
from magicclay.render.camera import Cameras
from magicclay.render.mesh_renderer import render_mesh
from magicclay.usd.assets import load_obj

VIEWS = 6
CELL = 128
PIXEL_LR = 0.01  # Adam's step on pixels in [−1, 1]: a horn takes a few hundred steps to rise


def spot_head() -> SurfaceMesh:
    """The demo's Spot with its head selected, frozen as an edit freezes it (every vertex of a
    kept face), so its region frame and kept pixels are the edit's own."""
    points, faces, _ = load_obj(bundled_spot()[0])
    triangles = torch.tensor(faces, dtype=torch.long)
    selected = torch.zeros(len(faces), dtype=torch.bool)
    selected[torch.from_numpy(head_faces(points, faces))] = True
    return SurfaceMesh(torch.tensor(points, dtype=torch.float32), triangles,
                       frozen_from_selection(triangles, selected, len(points)))


def head_views(before: SurfaceMesh, seed: int) -> tuple[torch.Tensor, torch.Tensor, Cameras]:
    """(Spot's views, the concept horn's views), each (VIEWS, 4, 32, 32): the prior's images, and their cameras."""
    (spot, horn), cameras = region_views(before, [(before.vertices.numpy(), before.faces.numpy()), spot_with_horn()],
                                         VIEWS, torch.Generator().manual_seed(seed))
    return spot, horn, cameras


@torch.no_grad()
def kept_share(before: SurfaceMesh, cameras: Cameras) -> torch.Tensor:
    """(VIEWS, 1, 32, 32): the share of each pixel of `cameras`' views that shows a kept face,
    the pixels the edit's guidance mask holds."""
    _, frame = region_frame(before)
    renders = render_mesh(frame.normalization.to_frame(before.vertices), before.faces, cameras, RENDER_RESOLUTION)
    kept = kept_pixels(renders, before.fully_frozen_faces())
    return downsample(kept[..., None].float(), IMAGE_SIZE).permute(0, 3, 1, 2)


def pixel_sds(model, prompt: str, views: torch.Tensor, cameras: Cameras, held: torch.Tensor, steps: int,
              guidance_scale: float, max_step: float, seed: int) -> torch.Tensor:
    """`views` (B, 4, 32, 32) after `steps` Adam steps of the SDS gradient on their pixels, the
    `held` (B, 1, 32, 32) share of each pixel not pulled."""
    config = sds_config({"guidance_scale": guidance_scale, "max_step_fraction": max_step, "max_step_fraction_end": max_step})
    guidance = SDSGuidance(model, embed_prompt(model, prompt), config, seed)
    embeddings = guidance.text_embeddings(cameras, len(views))
    pixels = views.clone().requires_grad_()
    optimizer = torch.optim.Adam([pixels], lr=PIXEL_LR)
    for _ in range(steps):
        noise = torch.randn(views.shape, generator=guidance.generator)
        gradient = guidance.sds_gradient(pixels, guidance.sample_timesteps(len(views), 0), noise, embeddings)
        pixels.grad = gradient * (1.0 - held)
        optimizer.step()
        with torch.no_grad():
            pixels.clamp_(-1.0, 1.0)
    return pixels.detach()


def mask_image(held: torch.Tensor) -> torch.Tensor:
    """`held` (B, 1, h, w) as a picture row: white where pixels may change, black where held."""
    free = 1.0 - 2.0 * held
    return torch.cat([free, free, free, torch.ones_like(held)], dim=1)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, required=True)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--prompts", nargs="*", default=["a horn on top", "flat top", ""])
    parser.add_argument("--strengths", nargs="*", type=float, default=[0.5, 0.8])
    parser.add_argument("--guidance-scale", type=float, default=7.5)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--pixel-sds", type=int, metavar="STEPS",
                        help="rows of SDS on the pixels, kept pixels held, strengths as max timestep fractions")
    args = parser.parse_args(argv)
    model = load_diffusion_model(args.model, "cpu", LOW_RES_SDF)
    before = spot_head()
    spot, horn, cameras = head_views(before, args.seed)
    rows = [spot, horn]
    held = kept_share(before, cameras) if args.pixel_sds else None
    if held is not None:
        rows.append(mask_image(held))
    for prompt in args.prompts:
        for strength in args.strengths:
            if held is not None:
                rows.append(pixel_sds(model, prompt, spot, cameras, held, args.pixel_sds, args.guidance_scale, strength, args.seed))
            else:
                rows.append(sample(model, prompt, VIEWS, torch.Generator().manual_seed(args.seed), start=spot,
                                   strength=strength, guidance_scale=args.guidance_scale))
    write_png(args.out, picture(rows, CELL))
    print(f"wrote {args.out}: {len(args.prompts)} prompts × {len(args.strengths)} strengths, {VIEWS} views")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
