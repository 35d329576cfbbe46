"""`magicclay-usd demo`: the bundled Spot, its head selected, sculpted toward Spot-with-a-horn.

The embedded default guidance is reference guidance toward a concept model built here: the
bundled Spot plus a cone growing from its forehead (overlapping meshes render exactly like
their union, which is all the reference renders need).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import trimesh

from magicclay.atomic import replace_file, temporary_path, write_bytes
from magicclay.errors import EXIT_OK
from magicclay.hybrid.config import DRAFT_ITERATIONS, DRAFT_RESOLUTION, DRAFT_SETTINGS
from magicclay.usd.assets import build_spot_stage, bundled_spot, load_obj
from magicclay.usd.history import history_folder
from magicclay.usd.read import read_edit_input
from magicclay.usd.select_cmd import select_faces
from magicclay.usd.selection import faces_in_sphere

# Spot's head in its own (Y-up) coordinates: a ball around the face and the forehead, clear of
# Spot's own horns and ears. Next to thin kept features the SDF is least exact and the edited
# surface drifts with it (a ball 0.05 higher and further back met the horn roots: 11-13° seam
# ridges there at 64²).
HEAD_CENTRE = np.array([0.0, 0.52, -0.5])
HEAD_RADIUS = 0.3
# The horn of the concept model: a cone growing out of the forehead (HORN_BASE lies on the
# surface), pointing up and forward. It is organic rather than machined: it flares into the head
# over its first HORN_FLARE_HEIGHT (a fillet: a plain cone meets the head in a crease that folds
# every edge along it), and its tip is rounded (a sharp apex folds every edge around it). Below
# the surface the flare continues straight for HORN_SINK, so the horn crosses the curved head at
# a shallow angle and no part of its base shows. Its footprint stays inside the head selection
# with a ring of faces to spare, so the horn blends into the head before the selection border.
HORN_BASE = np.array([0.0, 0.66, -0.53])
HORN_AXIS = np.array([0.0, 0.8, -0.6])
HORN_RADIUS = 0.07
HORN_HEIGHT = 0.3
HORN_FLARE = 0.025
HORN_FLARE_HEIGHT = 0.06
HORN_SINK = 0.08
HORN_TIP_RADIUS = 0.035
HORN_PROFILE_SAMPLES = 24
HORN_TIP_SEGMENTS = 6
HORN_SECTIONS = 24
# The horn-region score: samples per surface and the margin around the selection ball.
HORN_EVAL_SAMPLES = 20_000
HORN_EVAL_MARGIN = 0.1
# The demo's second run: a sphere generated toward a prompt through the bundled shape prior.
DEMO_PROMPT = "a ball with a horn on top"
PROMPT_FOLDER = "prompt"
DEMO_ITERATIONS = DRAFT_ITERATIONS
DEMO_RESOLUTION = DRAFT_RESOLUTION
# The demo runs the draft preset (magicclay.hybrid.config.PRESETS); its settings without the
# length and the render size, for tests and experiments that pass those as flags.
DEMO_SETTINGS = DRAFT_SETTINGS


def horn_profile(radius: float = HORN_RADIUS, height: float = HORN_HEIGHT) -> np.ndarray:
    """(N, 2) (radius, height) of the horn's outline from the bottom of its sunk part to the tip."""
    flank = np.linspace(0.0, height - HORN_TIP_RADIUS, HORN_PROFILE_SAMPLES)
    cone = radius * (1.0 - flank / height) + HORN_FLARE * np.clip(1.0 - flank / HORN_FLARE_HEIGHT, 0.0, None) ** 2
    # The flank ends where the tip's quarter circle begins.
    cone[-1] = HORN_TIP_RADIUS
    arc = np.linspace(0.0, np.pi / 2, HORN_TIP_SEGMENTS + 1)[1:]
    tip = np.stack([HORN_TIP_RADIUS * np.cos(arc), flank[-1] + HORN_TIP_RADIUS * np.sin(arc)], axis=1)
    sunk = cone[0] + HORN_SINK * (cone[0] - cone[1]) / (flank[1] - flank[0])
    return np.concatenate([[[0.0, -HORN_SINK], [sunk, -HORN_SINK]], np.stack([cone, flank], axis=1), tip])


def horn_mesh(base=HORN_BASE, axis=HORN_AXIS, radius=HORN_RADIUS, height=HORN_HEIGHT) -> trimesh.Trimesh:
    """The closed horn (`horn_profile` revolved), growing from `base` along `axis`."""
    cone = trimesh.creation.revolve(horn_profile(radius, height), sections=HORN_SECTIONS)
    direction = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    cone.apply_transform(trimesh.geometry.align_vectors([0, 0, 1], direction))
    cone.apply_translation(base)
    return cone


def spot_with_horn() -> tuple[np.ndarray, np.ndarray]:
    """(points, faces) of the bundled Spot together with the horn."""
    obj, _ = bundled_spot()
    points, faces, _ = load_obj(obj)
    horn = horn_mesh()
    vertices = np.concatenate([points, np.asarray(horn.vertices, dtype=np.float32)])
    return vertices, np.concatenate([faces, np.asarray(horn.faces) + len(points)])


def horn_region_chamfer(points: np.ndarray, triangles: np.ndarray, samples: int = HORN_EVAL_SAMPLES, seed: int = 0) -> float:
    """Two-sided Chamfer distance between the head region (the selection ball plus a margin) of
    a mesh (points (N, 3), triangles (T, 3), Spot's local space) and of the concept model, on
    area-uniform samples; the boundary of Spot ∪ horn is sampled as each part outside the other."""
    import torch

    from magicclay.field.fit import sample_surface
    from magicclay.field.winding import winding_number
    from magicclay.mesh.metrics import chamfer_distance

    obj, _ = bundled_spot()
    spot_points, spot_faces, _ = load_obj(obj)
    horn = horn_mesh()
    parts = [(torch.from_numpy(spot_points), torch.from_numpy(spot_faces)),
             (torch.tensor(horn.vertices, dtype=torch.float32), torch.tensor(horn.faces))]
    target = []
    for i, (vertices, faces) in enumerate(parts):
        sampled = sample_surface(vertices, faces, samples, torch.Generator().manual_seed(seed + 1 + i))
        other_vertices, other_faces = parts[1 - i]
        target.append(sampled[winding_number(sampled, other_vertices, other_faces) < 0.5])
    result = sample_surface(torch.tensor(points, dtype=torch.float32), torch.tensor(triangles, dtype=torch.long),
                            samples, torch.Generator().manual_seed(seed))
    centre = torch.tensor(HEAD_CENTRE, dtype=torch.float32)

    def region(p):
        return p[(p - centre).norm(dim=1) < HEAD_RADIUS + HORN_EVAL_MARGIN]

    return chamfer_distance(region(result), region(torch.cat(target)))


def head_faces(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """The demo's head selection of a triangle mesh (points (N, 3), triangles (T, 3)): the sorted
    indices of the triangles whose centroid lies in the head ball."""
    return faces_in_sphere(points, np.full(len(triangles), 3), triangles.reshape(-1), HEAD_CENTRE, HEAD_RADIUS)


def head_change(points: np.ndarray, triangles: np.ndarray) -> dict[str, float]:
    """How an edited Spot (points (N, 3), triangles (T, 3), Spot's local space) differs from the
    bundled one at the head selection: `max_outward` (the largest distance of a vertex outside
    the input surface), `selection_radius` (of the selected vertices about their centroid) and,
    over the vertices inside the selection ball, the area-weighted mean curvature and the RMS
    deviation from it (roughness), each before and after. Curvatures are in 1/Spot units."""
    import torch

    from magicclay.field.winding import signed_distance
    from magicclay.mesh.metrics import mean_curvature, region_curvature

    obj, _ = bundled_spot()
    spot_points, spot_faces, _ = load_obj(obj)
    before_points, before_faces = torch.from_numpy(spot_points).double(), torch.from_numpy(spot_faces).long()
    after_points, after_faces = torch.from_numpy(np.asarray(points)).double(), torch.from_numpy(np.asarray(triangles)).long()
    centre = torch.tensor(HEAD_CENTRE, dtype=torch.float64)
    selected = before_points[torch.unique(before_faces[torch.from_numpy(head_faces(spot_points, spot_faces))])]
    radius = float((selected - selected.mean(dim=0)).norm(dim=1).max())
    outward = float(signed_distance(after_points, before_points, before_faces).max())
    curvature_before, rough_before = region_curvature(*mean_curvature(before_points, before_faces),
                                                      (before_points - centre).norm(dim=1) < HEAD_RADIUS)
    curvature_after, rough_after = region_curvature(*mean_curvature(after_points, after_faces),
                                                    (after_points - centre).norm(dim=1) < HEAD_RADIUS)
    return {"selection_radius": radius, "max_outward": outward, "max_outward_ratio": outward / radius,
            "mean_curvature_before": curvature_before, "mean_curvature_after": curvature_after,
            "roughness_before": rough_before, "roughness_after": rough_after}


SUMMARY = "summary.json"
SPOT_STAGE = "spot.usda"


def write_target(path: Path) -> Path:
    vertices, faces = spot_with_horn()
    with temporary_path(path) as temp:
        trimesh.Trimesh(vertices, faces, process=False).export(str(temp))
        replace_file(temp, path)
    return path


def build_demo_stage(out: Path) -> tuple[Path, str, int]:
    """The Spot shot stage with its head selected; returns (stage, prim, selected faces)."""
    stage_path, prim = build_spot_stage(out / SPOT_STAGE)
    edit_input = read_edit_input(stage_path, prim, require_selection=False)
    faces = faces_in_sphere(edit_input.points, edit_input.counts, edit_input.indices, HEAD_CENTRE, HEAD_RADIUS)
    select_faces(stage_path, prim, faces=faces)
    return stage_path, prim, len(faces)


def run_demo(out: Path, iterations: int = DEMO_ITERATIONS, resolution: int = DEMO_RESOLUTION, prompt_edit: bool = True) -> int:
    """The reference-guided edit of Spot's head toward the horn concept model (in `out`), then a
    prompt-guided run through the bundled shape prior (in `out`/PROMPT_FOLDER): a sphere
    generated toward DEMO_PROMPT, the kind of shape the prior knows (on Spot's head its edits are
    not acceptable yet: docs/experiments.md). Each with previews and a report."""
    from magicclay.editing import edit, generate
    from magicclay.recipes import reference, sds
    from magicclay.hybrid.config import build_config
    from magicclay.hybrid.events import ProgressPrinter

    config = build_config(None, seed=0, device="auto", iterations=iterations, resolution=resolution, preset="draft")
    start_demo_folder(out)
    stage_path, prim, selected = build_demo_stage(_demo_folder(out))
    target = write_target(out / "spot_with_horn.obj")
    report = edit(stage_path, reference(target), prim=prim, config=config, events=[ProgressPrinter()],
                  preview=out / "previews", label="horn")
    edits = {"horn": _record(out, report, f"{selected} head faces of {prim} edited toward {target.name}")}
    if prompt_edit:
        folder = _demo_folder(out / PROMPT_FOLDER)
        report = generate(folder / "ball.usda", sds(None, DEMO_PROMPT), primitive="sphere", config=config,
                          events=[ProgressPrinter()], preview=folder / "previews", label="prompt")
        edits["prompt"] = _record(folder, report, f"a sphere generated toward {DEMO_PROMPT!r}")
    write_bytes(out / SUMMARY, json.dumps({**edits["horn"], "edits": edits}).encode())
    return EXIT_OK


def start_demo_folder(out: Path) -> None:
    """A rerun starts over: a previous demo's folder (its summary.json or Spot's history folder)
    is removed, so a second `make demo` neither stacks a second edit on the first nor stops at
    the prompt run's existing stage; any other non-empty folder is refused (InputError)."""
    import shutil

    from magicclay.errors import InputError

    if not out.exists() or not any(out.iterdir()):
        return
    if not ((out / SUMMARY).exists() or history_folder(out / SPOT_STAGE).is_dir()):
        raise InputError(f"--out {out}: exists and holds no earlier demo; name a new or empty folder")
    shutil.rmtree(out)


def _record(folder: Path, report, what: str) -> dict[str, str]:
    """Writes the run's report into `folder`, says what it did; returns its summary entry."""
    from magicclay.editing import write_report

    summary = report.to_dict()
    write_report(folder / "report.json", summary)
    print(f"demo: {what}")
    print(f"demo: {summary['edit_id']} {summary['faces_before']} -> {summary['faces_after']} faces, "
          f"frozen max change {summary['frozen_max_abs_change']}, {summary['seconds']:.0f} s on {summary['device']}")
    print(f"demo: stage {report.root_layer}, previews in {folder / 'previews'}, report {folder / 'report.json'}")
    return {"stage": str(report.root_layer), "report": str(folder / "report.json")}


def _demo_folder(folder: Path) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    return folder
