"""The clean-results acceptance matrix: the demo edit at 200, 800 and 2,000 iterations at 64² and
128², and `generate --reference` sphere -> Spot at 300 and 1,000 iterations at 128², each through
the product's CLI with the quality gate on; quality figures from the reports, accuracy from the
composed stages.

    python pipelines/experiments/quality_matrix.py --out experiment-quality [--jobs 2] [--only demo-200-64 ...]

Writes OUT/results.json and prints a markdown table (docs/experiments.md keeps the measured one).
Runs go `--jobs` at a time, each with one intra-op thread.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import torch

from magicclay.demo import horn_region_chamfer
from magicclay.field.fit import sample_surface
from magicclay.mesh.metrics import chamfer_distance
from magicclay.usd.assets import bundled_spot, load_obj
from magicclay.usd.read import read_edit_input, triangulate

DEMO_RUNS = [(iterations, resolution) for resolution in (64, 128) for iterations in (200, 800, 2000)]
GENERATE_RUNS = [(300, 128), (1000, 128)]
GENERATE_SETTINGS = Path(__file__).with_name("generate_spot.py")
SAMPLES = 20_000
FIGURES = ("self_intersecting", "folded_edges", "slivers", "seam_ridge_p95_deg", "charts_per_1000_faces", "texel_density_ratio")


def run_names() -> list[str]:
    return [f"demo-{i}-{r}" for i, r in DEMO_RUNS] + [f"generate-{i}-{r}" for i, r in GENERATE_RUNS]


def command(name: str, folder: Path) -> list[str]:
    kind, iterations, resolution = name.split("-")
    if kind == "demo":
        return ["magicclay-usd", "demo", "--out", str(folder), "--iterations", iterations, "--resolution", resolution]
    return [sys.executable, str(GENERATE_SETTINGS), "--out", str(folder), "--iterations", iterations, "--resolution", resolution]


def run(name: str, out: Path) -> dict:
    folder = out / name  # the demo wants a new or empty folder: the log goes beside it
    out.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}"}
    started = time.monotonic()
    with open(out / f"{name}.log", "w") as log:
        code = subprocess.run(command(name, folder), stdout=log, stderr=subprocess.STDOUT, env=env).returncode
    report = json.loads((folder / "report.json").read_text())
    result = {"name": name, "exit_code": code, "seconds": round(time.monotonic() - started, 1),
              "quality": report.get("quality", {}), "faces_after": report.get("faces_after"), "error": report.get("error")}
    if code == 0:
        result.update(accuracy(name, folder, report))
    return result


def composed(stage: Path, prim: str) -> tuple[np.ndarray, np.ndarray]:
    mesh = read_edit_input(stage, prim, require_selection=False)
    triangles, _, _ = triangulate(mesh.counts, mesh.indices)
    return mesh.points, triangles


def accuracy(name: str, folder: Path, report: dict) -> dict:
    if name.startswith("demo"):
        spot_points, spot_faces, _ = load_obj(bundled_spot()[0])
        before = horn_region_chamfer(spot_points, spot_faces)
        after = horn_region_chamfer(*composed(folder / "spot.usda", report["prim"]))
        return {"horn_chamfer_before": before, "horn_chamfer_after": after, "horn_chamfer_reduction": 1 - after / before}
    points, triangles = composed(folder / "generate.usda", report["prim"])
    spot_points, spot_faces, _ = load_obj(bundled_spot()[0])

    def samples(p, t, seed):
        return sample_surface(torch.as_tensor(p, dtype=torch.float32), torch.as_tensor(t, dtype=torch.long), SAMPLES,
                              torch.Generator().manual_seed(seed))

    distance = chamfer_distance(samples(points, triangles, 0), samples(spot_points, spot_faces, 1))
    diagonal = float(np.linalg.norm(spot_points.max(0) - spot_points.min(0)))
    return {"chamfer_percent_of_diagonal": 100 * distance / diagonal}


def table(results: list[dict]) -> str:
    head = "| run | exit | " + " | ".join(FIGURES) + " | accuracy | seconds |"
    rows = [head, "|" + "---|" * (len(FIGURES) + 4)]
    for r in results:
        q = r["quality"]
        cells = [f"{100 * q[f]:.2f}%" if f in ("self_intersecting", "folded_edges", "slivers") and f in q
                 else (f"{q[f]:.2f}" if q.get(f) is not None else "–") for f in FIGURES]
        if "horn_chamfer_reduction" in r:
            score = f"horn Chamfer {100 * r['horn_chamfer_reduction']:.0f}% lower"
        elif "chamfer_percent_of_diagonal" in r:
            score = f"{r['chamfer_percent_of_diagonal']:.2f}% of diagonal"
        else:
            score = r.get("error") or "–"
        rows.append(f"| {r['name']} | {r['exit_code']} | " + " | ".join(cells) + f" | {score} | {r['seconds']:.0f} |")
    return "\n".join(rows)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--only", nargs="+", action="extend", choices=run_names(),
                        help="a subset of the runs (repeatable: each adds to the last)")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    names = args.only or run_names()
    with ThreadPoolExecutor(max_workers=args.jobs) as pool:
        results = list(pool.map(lambda name: run(name, args.out), names))
    (args.out / "results.json").write_text(json.dumps(results, indent=2) + "\n")
    print(table(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
