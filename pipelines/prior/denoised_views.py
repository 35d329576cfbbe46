"""What a shape prior makes of an edit's own views: the demo's Spot with its head selected, seen
through the region-framed edit's cameras (magicclay.hybrid.region, the prior's own framing),
noised part-way and denoised under each prompt (SDEdit: DDIM with classifier-free guidance).
SDS pulls the renders toward such pictures, so this shows where a prompt wants its part to grow
before an edit is run. Rows: the views, the demo's concept horn in the same views, then each
prompt at each strength.

    python pipelines/prior/denoised_views.py --model magicclay/data/shape_prior --out denoised.png \\
        [--prompts "a horn on top" "flat top" ""] [--strengths 0.5 0.8] [--guidance-scale 7.5]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from samples import picture, sample
from train import region_views

from magicclay.demo import bundled_spot, head_faces, spot_with_horn
from magicclay.guidance.score_distillation import LOW_RES_SDF, load_diffusion_model
from magicclay.mesh.surface import SurfaceMesh
from magicclay.preview import write_png
from magicclay.usd.assets import load_obj

VIEWS = 6
CELL = 128


def head_views(seed: int) -> list[torch.Tensor]:
    """[Spot's views, the concept horn's views], each (VIEWS, 4, 32, 32): the prior's images."""
    points, faces, _ = load_obj(bundled_spot()[0])
    frozen = np.ones(len(points), dtype=bool)
    frozen[faces[head_faces(points, faces)].reshape(-1)] = False
    before = SurfaceMesh(torch.tensor(points, dtype=torch.float32), torch.tensor(faces, dtype=torch.long),
                         torch.from_numpy(frozen))
    images, _ = region_views(before, [(points, faces), spot_with_horn()], VIEWS, torch.Generator().manual_seed(seed))
    return images


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, required=True)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--prompts", nargs="*", default=["a horn on top", "flat top", ""])
    parser.add_argument("--strengths", nargs="*", type=float, default=[0.5, 0.8])
    parser.add_argument("--guidance-scale", type=float, default=7.5)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    model = load_diffusion_model(args.model, "cpu", LOW_RES_SDF)
    spot, horn = head_views(args.seed)
    rows = [spot, horn]
    for prompt in args.prompts:
        for strength in args.strengths:
            generator = torch.Generator().manual_seed(args.seed)
            rows.append(sample(model, prompt, VIEWS, generator, start=spot, strength=strength,
                               guidance_scale=args.guidance_scale))
    write_png(args.out, picture(rows, CELL))
    print(f"wrote {args.out}: {len(args.prompts)} prompts × {len(args.strengths)} strengths, {VIEWS} views")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
