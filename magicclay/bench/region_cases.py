"""Small selections on large assets: the bundled Spot subdivided, a ball on its cheek selected,
and a reference that pushes a bump out of the cheek. Shared by the region benchmark
(`magicclay.bench.region`), its tests and docs/experiments.md.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

from magicclay.atomic import replace_file, temporary_path
from magicclay.usd.assets import build_stage, bundled_spot, load_obj

# A point on Spot's right cheek (its own Y-up coordinates, on the surface) and its outward normal.
CHEEK_POINT = np.array([0.2954, 0.3954, -0.5401])
# The bump of the reference: height and radius as fractions of the selection ball's radius; it
# falls smoothly to zero ((1 − (r/R)²)² profile) inside the ball.
BUMP_HEIGHT = 0.5
BUMP_RADIUS = 0.8
# Chamfer samples over the scored region (the ball plus a margin of half its radius).
SCORE_SAMPLES = 20_000
SCORE_MARGIN = 0.5


@dataclass(frozen=True)
class CheekCase:
    stage: Path
    prim: str
    target: Path
    centre: np.ndarray
    radius: float
    faces: int
    selected: int


def subdivided_spot(min_faces: int) -> tuple[np.ndarray, np.ndarray]:
    """(points, faces) of the bundled Spot, midpoint-subdivided until it has `min_faces` faces
    (each subdivision quadruples them: 5,856 → 23,424 → 93,696 → 374,784 → 1,499,136)."""
    points, faces, _ = load_obj(bundled_spot()[0])
    points, faces = points.astype(np.float64), faces.astype(np.int64)
    while len(faces) < min_faces:
        points, faces = trimesh.remesh.subdivide(points, faces)
    return points.astype(np.float32), faces.astype(np.int64)


def ball_radius_for(points: np.ndarray, faces: np.ndarray, centre: np.ndarray, count: int) -> float:
    """The radius of the ball about `centre` that holds about `count` faces (by centroid)."""
    distance = np.linalg.norm(points[faces].mean(axis=1) - centre, axis=1)
    return float(np.partition(distance, count)[count])


def bump(points: np.ndarray, faces: np.ndarray, centre: np.ndarray, radius: float) -> np.ndarray:
    """`points` with the bump pushed out along the vertex normals near `centre`."""
    normals = trimesh.Trimesh(points, faces, process=False).vertex_normals
    reach = BUMP_RADIUS * radius
    r = np.linalg.norm(points - centre, axis=1) / reach
    height = BUMP_HEIGHT * radius * np.clip(1.0 - r**2, 0.0, None) ** 2
    return (points + height[:, None] * normals).astype(np.float32)


def build_cheek_case(out: Path, min_faces: int, selected_faces: int = 300) -> CheekCase:
    """Spot with at least `min_faces` faces (no texture) and a ball of about `selected_faces`
    faces on its cheek selected, with the bumped reference beside it as an OBJ."""
    from magicclay.usd.read import read_edit_input
    from magicclay.usd.select_cmd import select_faces
    from magicclay.usd.selection import faces_in_sphere

    points, faces = subdivided_spot(min_faces)
    centre = points[np.argmin(np.linalg.norm(points - CHEEK_POINT, axis=1))].astype(np.float64)
    radius = ball_radius_for(points, faces, centre, selected_faces)
    stage, prim = build_stage(out / "spot_dense.usda", points, faces, name="Spot")
    edit_input = read_edit_input(stage, prim, require_selection=False)
    chosen = faces_in_sphere(edit_input.points, edit_input.counts, edit_input.indices, centre, radius)
    select_faces(stage, prim, faces=chosen)
    target = out / "spot_dense_bump.obj"
    with temporary_path(target) as temp:
        trimesh.Trimesh(bump(points, faces, centre, radius), faces, process=False).export(str(temp), file_type="obj")
        replace_file(temp, target)
    return CheekCase(stage, prim, target, centre, radius, len(faces), len(chosen))


def region_chamfer(points: np.ndarray, triangles: np.ndarray, target: Path, centre: np.ndarray, radius: float,
                   seed: int = 0) -> float:
    """Two-sided Chamfer distance between a mesh and the `target` OBJ inside the scored ball
    (the selection ball grown by SCORE_MARGIN), on area-uniform samples."""
    import torch

    from magicclay.field.fit import sample_surface
    from magicclay.mesh.metrics import chamfer_distance

    reference = trimesh.load(str(target), force="mesh", process=False)
    limit = radius * (1.0 + SCORE_MARGIN)
    centre_t = torch.tensor(centre, dtype=torch.float32)

    def scored(vertices: np.ndarray, faces: np.ndarray, offset: int) -> torch.Tensor:
        vertices_t, faces_t = torch.tensor(vertices, dtype=torch.float32), torch.tensor(faces, dtype=torch.long)
        near = (vertices_t[faces_t] - centre_t).norm(dim=-1).amin(dim=1) < limit * 1.5
        sampled = sample_surface(vertices_t, faces_t[near], SCORE_SAMPLES, torch.Generator().manual_seed(seed + offset))
        return sampled[(sampled - centre_t).norm(dim=1) < limit]

    return chamfer_distance(scored(points, triangles, 0), scored(np.asarray(reference.vertices), np.asarray(reference.faces), 1))
