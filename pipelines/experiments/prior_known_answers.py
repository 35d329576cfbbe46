"""Known answers of the bundled shape prior, at draft settings (64², quality gate off so every
figure is seen), in three settings:

* Spot's head selection (the demo's stage; Spot is not in the prior's training data): each
  prompt's edit is measured by `magicclay.demo.head_change` (outward displacement against the
  selection radius, mean curvature and roughness of the head before and after);
* `generate` from a sphere (`--sphere`; the prior's own kind of shape): measured by
  `sphere_change` (the top's height above the sphere, the top cap's mean curvature, roughness);
* an edit of the sphere's top cap alone (`--cap`): the same figures, with a selection border;

and each by the edit's own quality figures.

    python pipelines/experiments/prior_known_answers.py --out experiment-prior [--iterations 200] [--sphere | --cap]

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

from magicclay.api import edit, generate
from magicclay.demo import DEMO_RESOLUTION, build_demo_stage, head_change
from magicclay.recipes import sds
from magicclay.guidance.shape_prior import bundled_prior, trained_framing
from magicclay.hybrid.config import build_config
from magicclay.usd.read import triangulate

PROMPTS = ("a horn on top", "flat top", "spiky", "")
SPHERE_PROMPTS = ("a ball with a horn on top", "a ball with a flat top", "a spiky ball", "")
# The top cap of a generated sphere: vertices above this fraction of its radius.
TOP_CAP = 0.5
# `--cap`: the selected top of the sphere, faces above this fraction of its radius.
CAP_SELECTION = 0.3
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

    low, high = (replace(c, view_dependent_prompt=False) for c in (config.sds_low, config.sds_high))
    return sds_pair(load_diffusion_model(bundled_prior(), "cpu", low), "", low, high, config.seed)


def _slug(prompt: str) -> str:
    return re.sub(r"[^a-z0-9]+", "-", prompt).strip("-") or "empty-prompt"


def _guided(prompt: str, iterations: int, seed: int, config_file: Path | None):
    """The draft settings (gate off) with `config_file` over them, and the prompt's guidance."""
    config = build_config(config_file, seed=seed, device="cpu", iterations=iterations, resolution=DEMO_RESOLUTION,
                          quality_gate=False, preset="draft")
    if prompt:
        return config, sds(None, prompt)
    # A ready guidance names no framing: the empty prompt is framed as the prior's prompts are.
    framing = trained_framing(bundled_prior())
    if framing is not None and config.region.framing == "auto":
        config = replace(config, region=replace(config.region, framing=framing))
    return config, unconditional(config)


def _row(prompt: str, slug: str, figures: dict, report) -> dict:
    return {"prompt": prompt, "slug": slug, **figures, **{k: report.quality[k] for k in QUALITY_KEYS},
            "seconds": report.seconds}


def run_prompt(prompt: str, out: Path, iterations: int, seed: int, config_file: Path | None = None) -> dict:
    slug = _slug(prompt)
    stage, prim, _ = build_demo_stage(out / slug)
    config, guidance = _guided(prompt, iterations, seed, config_file)
    report = edit(stage, guidance, prim=prim, config=config, preview=out / slug / "previews", label=slug)
    return _row(prompt, slug, head_change(*composed_mesh(stage, prim)), report)


def sphere_change(points: np.ndarray, triangles: np.ndarray) -> dict[str, float]:
    """The shape of a mesh generated from the primitive sphere (Y up), about its own area
    centroid: `top_protrusion`, how far its top reaches above the centroid beyond its largest
    horizontal radius, as a fraction of that radius (0 on a sphere, > 0 for a horn, < 0 for a
    flattened top); the mean curvature of its top cap (the vertices more than TOP_CAP radii above
    the centroid) in units of 1/radius (1 on a sphere); and its roughness in the same unit (0 on
    a sphere) (magicclay.mesh.metrics.region_curvature)."""
    import torch

    from magicclay.mesh.metrics import mean_curvature, region_curvature

    vertices, faces = torch.from_numpy(points), torch.from_numpy(triangles).long()
    curvature, area = mean_curvature(vertices, faces)
    centroid = (area[:, None] * vertices).sum(dim=0) / area.sum()
    offset = vertices - centroid
    radius = float(offset[:, [0, 2]].norm(dim=1).max())
    cap_curvature, _ = region_curvature(curvature, area, offset[:, 1] > TOP_CAP * radius)
    _, roughness = region_curvature(curvature, area, torch.ones(len(vertices), dtype=torch.bool))
    return {"top_protrusion": float(offset[:, 1].max()) / radius - 1.0, "top_curvature": cap_curvature * radius,
            "roughness": roughness * radius}


def run_sphere(prompt: str, out: Path, iterations: int, seed: int, config_file: Path | None = None) -> dict:
    slug = "sphere-" + _slug(prompt)
    config, guidance = _guided(prompt, iterations, seed, config_file)
    report = generate(out / slug / "generated.usda", guidance, config=config, preview=out / slug / "previews", label=slug)
    return _row(prompt, slug, sphere_change(*composed_mesh(report.root_layer, report.prim)), report)


def run_cap(prompt: str, out: Path, iterations: int, seed: int, config_file: Path | None = None) -> dict:
    """The sphere again, but only its top cap selected (faces whose centroid lies above
    CAP_SELECTION radii): whether a prompt grows its part inside a partial selection, and how
    the selection's border takes it."""
    from magicclay.usd.assets import build_primitive_stage
    from magicclay.usd.read import read_edit_input
    from magicclay.usd.select_cmd import select_faces

    slug = "cap-" + _slug(prompt)
    stage, prim = build_primitive_stage(out / slug / "ball.usda", "sphere")
    primitive = read_edit_input(stage, prim, require_selection=False)
    corners = primitive.points[triangulate(primitive.counts, primitive.indices)[0]]
    radius = float(np.linalg.norm(primitive.points, axis=1).max())
    select_faces(stage, prim, faces=np.flatnonzero(corners.mean(axis=1)[:, 1] > CAP_SELECTION * radius))
    config, guidance = _guided(prompt, iterations, seed, config_file)
    report = edit(stage, guidance, prim=prim, config=config, preview=out / slug / "previews", label=slug)
    return _row(prompt, slug, sphere_change(*composed_mesh(stage, prim)), report)


def sphere_table(rows: list[dict]) -> str:
    lines = ["| prompt | top protrusion (sphere: 0) | top-cap curvature (sphere: 1) | "
             "roughness (sphere: 0) | self-intersecting | folded edges | slivers | seam ridge p95 |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['prompt']!r} | {r['top_protrusion']:.2f} | {r['top_curvature']:.2f} | "
                     f"{r['roughness']:.2f} | {r['self_intersecting']:.3f} | {r['folded_edges']:.3f} | {r['slivers']:.3f} | "
                     f"{r['seam_ridge_p95_deg']:.1f}° |")
    return "\n".join(lines) + "\n"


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
    parser.add_argument("--prompts", nargs="*", help=f"default: {PROMPTS}, with --sphere {SPHERE_PROMPTS}")
    parser.add_argument("--sphere", action="store_true", help="generate from a sphere instead of editing Spot's head")
    parser.add_argument("--cap", action="store_true", help="edit a sphere's selected top cap (sphere prompts and table)")
    parser.add_argument("--config", type=Path, help="TOML overrides on the draft preset (as `edit --config`)")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    run, prompts, tabulate = (run_sphere, SPHERE_PROMPTS, sphere_table) if args.sphere else (run_prompt, PROMPTS, table)
    if args.cap:
        run, prompts, tabulate = run_cap, SPHERE_PROMPTS, sphere_table
    rows = []
    for prompt in args.prompts if args.prompts is not None else prompts:
        rows.append(run(prompt, args.out, args.iterations, args.seed, args.config))
        print(json.dumps(rows[-1]), flush=True)
    (args.out / "results.json").write_text(json.dumps({"iterations": args.iterations, "rows": rows}, indent=2) + "\n")
    (args.out / "table.md").write_text(tabulate(rows))
    print(tabulate(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
