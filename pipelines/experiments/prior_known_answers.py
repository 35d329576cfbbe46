"""Known answers of the bundled shape prior on Spot's head selection (the demo's stage, draft
settings at 64², quality gate off so every figure is seen): each prompt's edit is measured by
`magicclay.demo.head_change` (outward displacement against the selection radius, mean curvature
and roughness of the head before and after) and by the edit's own quality figures.

    python pipelines/experiments/prior_known_answers.py --out experiment-prior [--iterations 200]

Writes results.json, table.md and each edit's stage and previews into --out. The empty prompt
runs unconditional SDS (the prompted and unprompted estimates are the same, so classifier-free
guidance adds nothing): the baseline that the prompted edits must move the head further than.
"""

from __future__ import annotations

import argparse
import json
import re
from dataclasses import replace
from pathlib import Path

import numpy as np
from pxr import Usd, UsdGeom

from magicclay.api import edit
from magicclay.demo import DEMO_RESOLUTION, build_demo_stage, head_change
from magicclay.guidance import sds
from magicclay.hybrid.config import build_config
from magicclay.usd.read import triangulate

PROMPTS = ("a horn on top", "flat top", "spiky", "")
QUALITY_KEYS = ("self_intersecting", "folded_edges", "slivers", "seam_ridge_p95_deg")


def composed_mesh(stage_path: Path, prim: str) -> tuple[np.ndarray, np.ndarray]:
    stage = Usd.Stage.Open(str(stage_path))  # held: the prim is invalid once its stage is gone
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath(prim))
    points = np.asarray(mesh.GetPointsAttr().Get(), dtype=np.float64)
    counts, indices = np.asarray(mesh.GetFaceVertexCountsAttr().Get()), np.asarray(mesh.GetFaceVertexIndicesAttr().Get())
    return points, triangulate(counts, indices)[0]


def unconditional(config):
    """The empty prompt's guidance pair: no view suffixes, so both UNet passes read the same states."""
    from magicclay.guidance.score_distillation import load_diffusion_model, sds_pair
    from magicclay.guidance.shape_prior import bundled_prior

    low, high = (replace(c, view_dependent_prompt=False) for c in (config.sds_low, config.sds_high))
    return sds_pair(load_diffusion_model(bundled_prior(), "cpu", low), "", low, high, config.seed)


def run_prompt(prompt: str, out: Path, iterations: int, seed: int, config_file: Path | None = None) -> dict:
    slug = re.sub(r"[^a-z0-9]+", "-", prompt).strip("-") or "empty-prompt"
    stage, prim, _ = build_demo_stage(out / slug)
    config = build_config(config_file, seed=seed, device="cpu", iterations=iterations, resolution=DEMO_RESOLUTION,
                          quality_gate=False, preset="draft")
    guidance = sds(None, prompt) if prompt else unconditional(config)
    report = edit(stage, guidance, prim=prim, config=config, preview=out / slug / "previews", label=slug)
    figures = head_change(*composed_mesh(stage, prim))
    return {"prompt": prompt, "slug": slug, **figures, **{k: report.quality[k] for k in QUALITY_KEYS},
            "seconds": report.seconds}


def table(rows: list[dict]) -> str:
    lines = ["| prompt | max outward / radius | mean curvature before → after | roughness before → after | "
             "self-intersecting | folded edges | slivers | seam ridge p95 |", "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['prompt']!r} | {r['max_outward_ratio']:.2f} | {r['mean_curvature_before']:.2f} → "
                     f"{r['mean_curvature_after']:.2f} | {r['roughness_before']:.2f} → {r['roughness_after']:.2f} | "
                     f"{r['self_intersecting']:.3f} | {r['folded_edges']:.3f} | {r['slivers']:.3f} | "
                     f"{r['seam_ridge_p95_deg']:.1f}° |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--iterations", type=int, default=200)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--prompts", nargs="*", default=list(PROMPTS))
    parser.add_argument("--config", type=Path, help="TOML overrides on the draft preset (as `edit --config`)")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    rows = []
    for prompt in args.prompts:
        rows.append(run_prompt(prompt, args.out, args.iterations, args.seed, args.config))
        print(json.dumps(rows[-1]), flush=True)
    (args.out / "results.json").write_text(json.dumps({"iterations": args.iterations, "rows": rows}, indent=2) + "\n")
    (args.out / "table.md").write_text(table(rows))
    print(table(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
