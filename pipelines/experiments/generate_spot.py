"""Reference-to-3D (the paper's Table 1 setting with reference guidance): `magicclay-usd generate`
from a sphere toward Spot, scored by the two-sided Chamfer distance to Spot.

    python pipelines/experiments/generate_spot.py --out experiment-generate [--iterations 300 --resolution 128]

Runs the product's CLI (the same path a user takes), then samples the composed result and
Spot uniformly by area and writes results.json (distance in units and in % of Spot's
bounding-box diagonal) and the report of the run into --out.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

from magicclay.field.fit import sample_surface
from magicclay.mesh.metrics import chamfer_distance
from magicclay.usd.assets import bundled_spot, load_obj
from magicclay.usd.read import read_edit_input, triangulate

# The demo's CPU-sized field and schedule (magicclay.demo.DEMO_SETTINGS) with a shorter warm-up:
# a sphere has no detail worth a long consistency-only phase.
SETTINGS = """
[schedule]
warmup_iterations = 20
roar_every = 20
checkpoint_every = 100
lr_tail_iterations = 50
[sdf]
levels = 12
log2_table_size = 16
fit_steps = 200
fit_batch = 4096
fit_pool = 32768
[render]
volume_samples = 32
sdf_resolution = {sdf_resolution}
[loss]
freeze_samples = 20000
"""
SAMPLES = 20_000


def surface_samples(vertices: np.ndarray, triangles: np.ndarray, seed: int) -> torch.Tensor:
    generator = torch.Generator().manual_seed(seed)
    return sample_surface(torch.as_tensor(vertices, dtype=torch.float32), torch.as_tensor(triangles, dtype=torch.long),
                          SAMPLES, generator)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--iterations", type=int, default=300)
    parser.add_argument("--resolution", type=int, default=128)
    parser.add_argument("--sdf-resolution", type=int, default=64)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--reference", type=Path, default=None, help="target mesh (default: the bundled Spot)")
    args = parser.parse_args()
    args.reference = args.reference or bundled_spot()[0]
    args.out.mkdir(parents=True, exist_ok=True)
    config = args.out / "settings.toml"
    config.write_text(SETTINGS.format(sdf_resolution=args.sdf_resolution))
    stage, report = args.out / "generate.usda", args.out / "report.json"
    command = ["magicclay-usd", "generate", "--reference", str(args.reference), "--output", str(stage),
               "--iterations", str(args.iterations), "--resolution", str(args.resolution), "--seed", str(args.seed),
               "--config", str(config), "--json", str(report), "--preview", str(args.out / "preview")]
    started = time.monotonic()
    subprocess.run(command, check=True)
    seconds = time.monotonic() - started
    result = read_edit_input(stage, json.loads(report.read_text())["prim"], require_selection=False)
    triangles, _, _ = triangulate(result.counts, result.indices)
    spot_points, spot_faces, _ = load_obj(args.reference)
    distance = chamfer_distance(surface_samples(result.points, triangles, args.seed),
                                surface_samples(spot_points, spot_faces, args.seed + 1))
    diagonal = float(np.linalg.norm(spot_points.max(0) - spot_points.min(0)))
    summary = {"iterations": args.iterations, "resolution": args.resolution, "sdf_resolution": args.sdf_resolution,
               "seed": args.seed, "chamfer": distance, "diagonal": diagonal, "chamfer_percent": 100 * distance / diagonal,
               "faces": int(len(result.counts)), "seconds": seconds, "threads": torch.get_num_threads()}
    (args.out / "results.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
