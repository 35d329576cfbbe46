"""How an edit of a subdivision cage hands back a cage: two strategies measured on one edit.

    python pipelines/experiments/cage_strategies.py --stage suzanne.usda --target suzanne-nose.usda \
        --sphere 0,-0.83,-0.2,0.45 --out experiment-cage [--iterations 200]

* fixed: the product's edit of a cage (the cage's points move, its limit surface is optimised,
  its polygons come back as authored);
* triangles: the edit as it treats a mesh without subdivision (`subdivisionScheme = none` over
  the cage: ROAR remeshes the region into triangles), whose region triangles are then paired into
  quads by MeshLab (`meshing_tri_to_quad_by_smart_triangle_pairing`, the border kept), and the
  result read as a Catmull–Clark cage again.

For each: the region's share of quads, extraordinary points, polygons after over before, open
edges (T-junctions, cracks) and the limit surface's agreement with the target's limit surface
(magicclay.mesh.metrics.surface_agreement, region faces). Writes results.json into --out.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import torch
from pxr import Usd, UsdGeom

from magicclay.mesh.metrics import surface_agreement
from magicclay.mesh.quality import cage_figures
from magicclay.mesh.subdivision import SubdivisionRules, refine
from magicclay.usd.read import read_edit_input


def cli(*args: str) -> None:
    subprocess.run([sys.executable, "-m", "magicclay.cli", *args], check=True)


def limit_region(points: np.ndarray, counts: np.ndarray, indices: np.ndarray, region: np.ndarray,
                 rules: SubdivisionRules) -> tuple[torch.Tensor, torch.Tensor]:
    refined = refine(counts, indices, len(points), rules, 2)
    keep = region[refined.triangle_face]
    return torch.from_numpy(refined.stencil @ points.astype(np.float64)), torch.from_numpy(refined.triangles[keep])


def fixed(args, folder: Path) -> dict:
    stage = folder / args.stage.name
    cli("select", str(stage), "--sphere", args.sphere)
    cli("edit", str(stage), "--reference", str(args.target), "--preset", "draft", "--iterations", str(args.iterations),
        "--json", str(folder / "report.json"), "--no-quality-gate")
    root = Path(json.loads((folder / "report.json").read_text())["root_layer"])
    before, after = read_edit_input(stage, selection=None), read_edit_input(root)
    region = after.selected_faces
    return {"polygons": (after.counts, after.indices, region), "points": after.points, "rules": after.subdivision,
            "input": (before.counts, before.indices, region)}


def triangles(args, folder: Path) -> dict:
    import pymeshlab

    stage = folder / args.stage.name
    cli("select", str(stage), "--sphere", args.sphere)
    cage = read_edit_input(stage)
    flat = Usd.Stage.Open(str(stage))
    UsdGeom.Mesh(flat.GetPrimAtPath(cage.prim_path)).GetSubdivisionSchemeAttr().Set(UsdGeom.Tokens.none)
    flat.GetRootLayer().Save()
    cli("edit", str(stage), "--reference", str(args.target), "--preset", "draft", "--iterations", str(args.iterations),
        "--json", str(folder / "report.json"), "--no-quality-gate")
    root = Path(json.loads((folder / "report.json").read_text())["root_layer"])
    result = read_edit_input(root)
    polygon = np.split(result.indices, np.cumsum(result.counts)[:-1])
    region = result.selected_faces
    patch = np.asarray([p for p, r in zip(polygon, region) if r])
    meshset = pymeshlab.MeshSet()
    meshset.add_mesh(pymeshlab.Mesh(result.points.astype(np.float64), patch))
    meshset.meshing_tri_to_quad_by_smart_triangle_pairing()
    paired = [list(face) for face in meshset.current_mesh().polygonal_face_list()]
    kept = [list(p) for p, r in zip(polygon, region) if not r]
    faces = kept + paired
    counts = np.array([len(f) for f in faces])
    new_region = np.r_[np.zeros(len(kept), dtype=bool), np.ones(len(paired), dtype=bool)]
    return {"polygons": (counts, np.concatenate(faces), new_region), "points": result.points, "rules": cage.subdivision,
            "input": (cage.counts, cage.indices, cage.selected_faces)}


def measured(strategy: dict, target) -> dict:
    counts, indices, region = strategy["polygons"]
    figures = cage_figures(counts, indices, region, *strategy["input"])
    figures.update(surface_agreement(*limit_region(strategy["points"], counts, indices, region, strategy["rules"]), *target))
    return figures


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--stage", type=Path, required=True)
    parser.add_argument("--target", type=Path, required=True)
    parser.add_argument("--sphere", required=True, help="x,y,z,r of the selection in the mesh's local space")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--iterations", type=int, default=200)
    args = parser.parse_args()
    args.target = args.target.resolve()
    results = {}
    for name, strategy in (("fixed", fixed), ("triangles", triangles)):
        folder = args.out / name
        shutil.rmtree(folder, ignore_errors=True)
        folder.mkdir(parents=True)
        shutil.copy(args.stage, folder / args.stage.name)
        results[name] = strategy(args, folder)
    reference = read_edit_input(args.target, require_selection=False)
    region = results["fixed"]["polygons"][2]  # the target shares the cage's topology
    target = limit_region(reference.points, reference.counts, reference.indices, region, reference.subdivision)
    source = read_edit_input(args.stage, require_selection=False)
    report = {name: measured(strategy, target) for name, strategy in results.items()}
    report["input"] = surface_agreement(*limit_region(source.points, source.counts, source.indices, region, source.subdivision),
                                        *target)
    (args.out / "results.json").write_text(json.dumps(report, indent=2, default=float) + "\n")
    print(json.dumps(report, indent=2, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
