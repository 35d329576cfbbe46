"""The subdivision stencils against OpenSubdiv, as Blender's Subdivision Surface modifier runs it.

Each cage is written as a USD stage, imported by Blender's own USD importer with its
subdivision (creases, corners, interpolateBoundary and faceVaryingLinearInterpolation become the
modifier's settings), subdivided there, and compared with `magicclay.mesh.subdivision` applied to
what `magicclay.usd.subdivision` reads from the same stage: every refined point, and every
face corner's point and uv, to float tolerance.
"""

from __future__ import annotations

import json
import subprocess

import numpy as np
import pytest
from pxr import Sdf, Usd, UsdGeom, Vt
from scipy.spatial import cKDTree

from magicclay.mesh.subdivision import refine, refine_face_varying
from magicclay.usd.subdivision import read_subdivision
from tests.interop.test_blender_import import BLENDER_PYTHON, PROBE, PROBE_TIMEOUT_S

pytestmark = pytest.mark.skipif(not BLENDER_PYTHON.exists(), reason=f"no Blender venv at {BLENDER_PYTHON}: `make test` builds it")

LEVELS = 2
# Blender evaluates in float32.
TOLERANCE = 2e-5
# The modifier's limit surface isolates irregular features by this many levels (Blender's default
# is 3): at the default its points near a triangle's boundary corner sit 7e-3 off the limit,
# at 10 within float precision of it.
QUALITY = 10
# (interpolateBoundary, faceVaryingLinearInterpolation) of each mesh in the oracle stage.
CASES = [("edgeOnly", "all"), ("edgeAndCorner", "cornersPlus1"), ("edgeOnly", "boundaries"),
         ("edgeAndCorner", "cornersOnly"), ("edgeAndCorner", "none"), ("edgeAndCorner", "cornersPlus2")]


def cage() -> tuple[np.ndarray, list[list[int]], np.ndarray]:
    """(points (N, 3), polygons, corner uvs (C, 2)): an open, bumpy 3×3 grid of quads with a
    triangle and a pentagon on its border; the uvs have a seam down the grid's middle column."""
    points = [[x, y, 0.0] for y in range(4) for x in range(4)]
    bumps = {5: 0.7, 6: -0.3, 9: 0.4, 10: -0.5, 13: 0.2}
    for point, z in bumps.items():
        points[point][2] = z
    faces = [[j * 4 + i, j * 4 + i + 1, j * 4 + i + 5, j * 4 + i + 4] for j in range(3) for i in range(3)]
    points += [[4.0, 1.5, 0.1], [1.5, -1.0, 0.0], [2.5, -1.2, 0.3]]
    faces += [[3, 16, 7], [1, 0, 17, 18, 2]]
    uv = []
    for f, face in enumerate(faces):
        shift = 0.5 if f in (1, 4, 7) else 0.0  # the middle column is a chart of its own
        uv += [[points[p][0] / 4.0 + shift, (points[p][1] + 1.2) / 4.2] for p in face]
    return np.asarray(points, dtype=np.float32), faces, np.asarray(uv, dtype=np.float32)


# Sharp for one level, two, for ever, three (still sharp at the last level) and half a level, so
# that the last level holds darts and fading creases.
CREASES = {"indices": [5, 6, 6, 10, 9, 10, 5, 9, 1, 2, 6], "lengths": [2, 2, 2, 2, 3], "sharpness": [1.0, 2.0, 10.0, 3.0, 0.5]}
CORNERS = {"indices": [15, 9], "sharpness": [10.0, 1.0]}


def oracle_stage(path) -> list[str]:
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    points, faces, uv = cage()
    prims = []
    for k, (boundary, face_varying) in enumerate(CASES):
        mesh = UsdGeom.Mesh.Define(stage, f"/Cage{k}")
        mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(points))
        mesh.CreateFaceVertexCountsAttr([len(f) for f in faces])
        mesh.CreateFaceVertexIndicesAttr([p for f in faces for p in f])
        mesh.CreateInterpolateBoundaryAttr(boundary)
        mesh.CreateFaceVaryingLinearInterpolationAttr(face_varying)
        mesh.CreateCreaseIndicesAttr(CREASES["indices"])
        mesh.CreateCreaseLengthsAttr(CREASES["lengths"])
        mesh.CreateCreaseSharpnessesAttr(CREASES["sharpness"])
        mesh.CreateCornerIndicesAttr(CORNERS["indices"])
        mesh.CreateCornerSharpnessesAttr(CORNERS["sharpness"])
        UsdGeom.PrimvarsAPI(mesh).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray,
                                                UsdGeom.Tokens.faceVarying).Set(Vt.Vec2fArray.FromNumpy(uv))
        prims.append(f"/Cage{k}")
    stage.GetRootLayer().Save()
    return prims


def ours(stage_path, prim: str, limit: bool) -> tuple[np.ndarray, np.ndarray]:
    """(refined points (R, 3), corners (4Q, 5): each refined quad corner's point and uv)."""
    opened = Usd.Stage.Open(str(stage_path))  # prims hold their stage only weakly
    mesh = UsdGeom.Mesh(opened.GetPrimAtPath(prim))
    counts = np.asarray(mesh.GetFaceVertexCountsAttr().Get())
    indices = np.asarray(mesh.GetFaceVertexIndicesAttr().Get())
    points = np.asarray(mesh.GetPointsAttr().Get(), dtype=np.float64)
    uv = np.asarray(UsdGeom.PrimvarsAPI(mesh).GetPrimvar("st").Get(), dtype=np.float64)
    rules = read_subdivision(mesh, counts, indices, len(points))
    refined = refine(counts, indices, len(points), rules, LEVELS, limit)
    # Corners of one point with equal uvs share a value, as in Blender (the export is unindexed).
    values, ids = np.unique(uv, axis=0, return_inverse=True)
    fv = refine_face_varying(counts, indices, len(points), ids.ravel(), len(values), rules, LEVELS, limit)
    positions = refined.stencil @ points
    corners = np.concatenate([positions[refined.quads.ravel()], (fv.stencil @ values)[fv.quads.ravel()]], axis=1)
    return positions, corners


def blender(stage_path, folder, limit: bool) -> dict:
    report = folder / f"oracle-{limit}.json"
    command = [str(BLENDER_PYTHON), str(PROBE), str(stage_path), str(report), "--subdivision", str(LEVELS), "--refined",
               "--quality", str(QUALITY)]
    subprocess.run(command + ([] if limit else ["--no-limit"]), check=True, timeout=PROBE_TIMEOUT_S, capture_output=True)
    return json.loads(report.read_text())["meshes"]


def nearest(reference: np.ndarray, query: np.ndarray) -> float:
    return float(cKDTree(reference).query(query)[0].max())


@pytest.fixture(scope="module")
def stage(tmp_path_factory):
    folder = tmp_path_factory.mktemp("oracle")
    path = folder / "cages.usda"
    return path, folder, oracle_stage(path)


@pytest.mark.parametrize("limit", [True, False], ids=["limit", "refined"])
def test_stencils_agree_with_opensubdiv(stage, limit):
    path, folder, prims = stage
    meshes = blender(path, folder, limit)
    assert len(meshes) == len(prims)
    for prim, (boundary, face_varying) in zip(prims, CASES):
        view = next(m for name, m in meshes.items() if name == prim.strip("/"))
        assert view["modifiers"][0]["type"] == "SUBSURF"
        theirs = np.asarray(view["refined"]["points"], dtype=np.float64)
        positions, corners = ours(path, prim, limit)
        assert len(theirs) == len(positions), (boundary, face_varying)
        assert max(nearest(positions, theirs), nearest(theirs, positions)) < TOLERANCE, (boundary, face_varying)
        loops = np.asarray(view["refined"]["corners"], dtype=np.float64)
        their_corners = np.concatenate([theirs[loops[:, 0].astype(int)], loops[:, 1:]], axis=1)
        assert len(their_corners) == len(corners)
        gap = max(nearest(corners, their_corners), nearest(their_corners, corners))
        assert gap < TOLERANCE, (boundary, face_varying, gap)
