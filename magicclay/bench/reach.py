"""Reaching a reference (suite "reach" of `magicclay-usd bench`): how close a draft-preset edit
comes to a target that moves a feature, a head's short nose lengthened.

The edit is measured two ways against the target, on the region's faces: in 3D
(`magicclay.mesh.metrics.surface_agreement`: the Chamfer distance both ways, the normals' angle)
and in the edit's own views (normal maps of result and target from its camera rig, their mean
angle per pixel where both show the region, and the silhouettes' intersection over union).

The open face with touching lips (`lips_mesh`, a mouth slit whose lips cross, and a smile of
it) is the gate's test asset: its smile moves the lips along the surface, a few thousandths in
3D, below what a draft edit resolves.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np
import torch

LIPS_GRID = 40
MOUTH_ROW = 14  # y = -0.3 on the grid
MOUTH_CORNERS = (10, 30)  # x = -0.5 and 0.5
LIPS_OVERLAP = 0.005
# The lips: a ridge this high and this wide (a Gaussian across the mouth) along the mouth line,
# fading out past its corners.
LIP_HEIGHT = 0.12
LIP_WIDTH = 0.15
SMILE = 0.25
SMILE_REACH = 0.55
# The mouth and the cheeks around it, in the face's local space (x, y, z, radius).
MOUTH_SPHERE = (0.0, -0.3, 0.45, 0.65)
# The head: an icosphere of this radius and subdivision; its nose a Gaussian bump along +z of
# (length, width in radians) at the input and the target.
HEAD_RADIUS = 0.5
HEAD_SUBDIVISIONS = 4
SHORT_NOSE = (0.06, 0.28)
LONG_NOSE = (0.22, 0.24)
# The nose and the face around it: faces whose centroid lies within this angle of +z.
NOSE_SELECTION = 0.75
DRAFT_ITERATIONS = 200
QUICK_ITERATIONS = 50
VIEWS = 8


def lips_mesh(smile: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """(points, triangles) of the open face; `smile` bends the mouth, lips and slit, up by that
    much at its corners."""
    n = LIPS_GRID
    xs, ys = np.meshgrid(np.linspace(-1, 1, n + 1), np.linspace(-1, 1, n + 1))
    x, y = xs.ravel(), ys.ravel()
    mouth_y = -1 + 2 * MOUTH_ROW / n
    corner = np.cos(np.clip(x / 0.6, -1.0, 1.0) * np.pi / 2) ** 2
    lips = LIP_HEIGHT * np.exp(-(((y - mouth_y) / LIP_WIDTH) ** 2)) * corner
    points = np.stack([x, y, 0.5 * (1 - 0.3 * (x**2 + y**2)) + lips], axis=1)
    grid = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    left, right = MOUTH_CORNERS
    slit = grid[MOUTH_ROW, left + 1: right]
    lower = len(points) + np.arange(len(slit))
    points = np.concatenate([points, points[slit]])
    below = grid.copy()  # the points the faces under the slit use: its lower lip's own
    below[MOUTH_ROW, left + 1: right] = lower
    quads = np.asarray([[grid[r, c], grid[r, c + 1], top[r + 1, c + 1], top[r + 1, c]]
                        for r in range(n) for c in range(n) for top in [below if r + 1 == MOUTH_ROW else grid]])
    triangles = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
    bump = np.sin(np.pi * (np.arange(left + 1, right) - left) / (right - left))
    # Each lip reaches past the other, the upper one sunk behind the lower's edge: they cross.
    points[slit] += np.array([0.0, -2.0, -1.5]) * LIPS_OVERLAP * bump[:, None]
    points[lower] += np.array([0.0, 2.0, -1.0]) * LIPS_OVERLAP * bump[:, None]
    # The smile stays inside SMILE_REACH of the mouth's centre, which the selection holds.
    distance = np.hypot(points[:, 0], points[:, 1] - mouth_y) / SMILE_REACH
    reach = np.where(distance < 1.0, (1.0 - distance**2) ** 2, 0.0)
    points[:, 1] += smile * (points[:, 0] / 0.5) ** 2 * reach
    return points.astype(np.float32), triangles


def nose_head(nose: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    """(points, triangles) of a closed head (an icosphere) with a nose of (length, width)."""
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=HEAD_SUBDIVISIONS, radius=HEAD_RADIUS)
    points = np.asarray(sphere.vertices, dtype=np.float64)
    direction = points / np.linalg.norm(points, axis=1, keepdims=True)
    angle = np.arccos(np.clip(direction[:, 2], -1.0, 1.0))
    length, width = nose
    points = points + direction * (length * np.exp(-((angle / width) ** 2)))[:, None]
    return points.astype(np.float32), np.asarray(sphere.faces, dtype=np.int64)


def build_nose_case(folder: Path) -> tuple[Path, str, Path]:
    """(the head's stage with its nose selected, its mesh prim, the long-nosed target's stage)."""
    from magicclay.usd.assets import build_stage
    from magicclay.usd.select_cmd import select_faces

    points, triangles = nose_head(SHORT_NOSE)
    stage, prim = build_stage(folder / "head.usda", points, triangles, name="Head")
    target, _ = build_stage(folder / "long-nose.usda", nose_head(LONG_NOSE)[0], triangles, name="LongNose")
    centroids = points[triangles].mean(axis=1)
    facing = centroids[:, 2] / np.linalg.norm(centroids, axis=1)
    select_faces(stage, prim, np.flatnonzero(facing > np.cos(NOSE_SELECTION)))
    return stage, prim, target


def build_smile_case(folder: Path) -> tuple[Path, str, Path]:
    """(the face's stage with its mouth selected, its mesh prim, the smiling target's stage)."""
    from magicclay.usd.assets import build_stage
    from magicclay.usd.read import read_edit_input
    from magicclay.usd.select_cmd import select_faces
    from magicclay.usd.selection import faces_in_sphere

    points, triangles = lips_mesh()
    stage, prim = build_stage(folder / "face.usda", points, triangles, name="Face")
    target, _ = build_stage(folder / "smile.usda", lips_mesh(SMILE)[0], triangles, name="Smile")
    face = read_edit_input(stage, prim, require_selection=False)
    select_faces(stage, prim, faces_in_sphere(face.points, face.counts, face.indices, np.array(MOUTH_SPHERE[:3]), MOUTH_SPHERE[3]))
    return stage, prim, target


def measure_reach(result, original, target, plan, config, up_axis: str, views: int = VIEWS) -> dict[str, float]:
    """`surface_agreement` of the region and the views' agreement, for the input and the result
    (SurfaceMeshes in the input's coordinates, the target a (vertices, faces) pair)."""
    from magicclay.mesh.metrics import surface_agreement
    from magicclay.mesh.quality import target_region

    target_vertices, target_faces = target
    goal = target_region(target_vertices, target_faces, original)
    figures = {}
    for name, mesh in (("input", original), ("result", result)):
        region = ~mesh.fully_frozen_faces()
        for key, value in surface_agreement(mesh.vertices, mesh.faces, target_vertices, target_faces, region, goal).items():
            figures[f"{name}_{key}"] = value
        for key, value in view_agreement(mesh, target_vertices, target_faces, goal, plan, config, up_axis, views).items():
            figures[f"{name}_{key}"] = value
    return figures


def view_agreement(mesh, target_vertices: torch.Tensor, target_faces: torch.Tensor, target_region: torch.Tensor, plan, config,
                   up_axis: str, views: int) -> dict[str, float]:
    """The mean angle (degrees) between the normal maps of `mesh` and of the target from `views`
    cameras of the edit's rig, over the pixels where both show a surface and either shows its
    region, and the intersection over union of the pixels where each shows its region."""
    from magicclay.hybrid.loop import camera_rig
    from magicclay.render.mesh_renderer import render_mesh

    frame = plan.frame.normalization
    rig = camera_rig(config, plan.frame, up_axis)
    generator = torch.Generator().manual_seed(config.seed)
    region = ~mesh.fully_frozen_faces()
    resolution = config.render.mesh_resolution
    angles, overlap, union = [], 0, 0
    for _ in range(-(-views // config.render.batch)):
        camera = rig(0, generator)
        ours = render_mesh(frame.to_frame(mesh.vertices.float()), mesh.faces, camera, resolution)
        theirs = render_mesh(frame.to_frame(target_vertices.float()), target_faces, camera, resolution)
        ours_region, theirs_region = _shows(ours, region), _shows(theirs, target_region)
        both = (ours["opacity"][..., 0] > 0.5) & (theirs["opacity"][..., 0] > 0.5) & (ours_region | theirs_region)
        cosine = (ours["normal"] * theirs["normal"]).sum(-1).clamp(-1.0, 1.0)
        angles.append(torch.rad2deg(torch.arccos(cosine[both])))
        overlap, union = overlap + int((ours_region & theirs_region).sum()), union + int((ours_region | theirs_region).sum())
    angle = torch.cat(angles)
    return {"view_normal_angle_deg": float(angle.mean()) if len(angle) else 0.0, "view_silhouette_iou": overlap / max(union, 1)}


def _shows(render: dict[str, torch.Tensor], faces: torch.Tensor) -> torch.Tensor:
    """(B, H, W) bool: the pixels of a mesh render that show one of the (F,) flagged faces."""
    face_id = render["face_id"]
    return (face_id >= 0) & faces[face_id.clamp(min=0)]


def run_benchmarks(quick: bool, device: str) -> dict:
    """reference_reach: the nose case's figures after a draft-preset edit (the region's
    two-way Chamfer and normal angle to the target, input against result, and their ratios;
    the same in the edit's views), with its optimisation time. Quick: 50 iterations."""
    import magicclay.usd  # noqa: F401  (schema registration before pxr use)
    from magicclay.editing import plan_and_guidance
    from magicclay.recipes import reference
    from magicclay.hybrid.config import build_config
    from magicclay.hybrid.loop import run
    from magicclay.usd.shading import read_textured_input

    with tempfile.TemporaryDirectory() as folder:
        stage, prim, target = build_nose_case(Path(folder))
        config = build_config(None, 0, device, QUICK_ITERATIONS if quick else DRAFT_ITERATIONS, preset="draft")
        edit_input = read_textured_input(stage, prim)
        recipe = reference(target)
        plan, guidance = plan_and_guidance(edit_input, recipe, config, torch.device(device))
        started = time.perf_counter()
        result = run(edit_input, guidance, config, plan=plan)
        seconds = time.perf_counter() - started
        points, triangles = recipe.target(edit_input)
        figures = measure_reach(result.mesh, edit_input.surface_mesh(device), (torch.from_numpy(points).to(device),
                                torch.from_numpy(triangles).to(device)), plan, config, edit_input.local_up_axis)
    reach = {"chamfer_ratio": figures["input_chamfer"] / figures["result_chamfer"],
             "normal_angle_ratio": figures["result_normal_angle_deg"] / figures["input_normal_angle_deg"],
             "view_normal_angle_ratio": figures["result_view_normal_angle_deg"] / figures["input_view_normal_angle_deg"],
             **figures, "optimize_s": seconds, "iterations": config.schedule.iterations}
    return {"reference_reach": reach}
