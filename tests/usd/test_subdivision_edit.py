"""Subdivision-surface assets: their description read (and refused where unsupported), and an edit
of a Catmull–Clark quad cage through its limit surface, end to end on the CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest
from pxr import Usd, UsdGeom, Vt

from magicclay.cli import main
from magicclay.errors import EXIT_BAD_INPUT, EXIT_OK
from magicclay.mesh.subdivision import SubdivisionRules, refine
from magicclay.usd.read import read_edit_input
from tests.conftest import shared_data
from tests.hybrid.helpers import TINY_SETTINGS, settings_toml
from tests.usd.helpers import cage_stage, folder_digest, quad_sphere

CAGE = 3
# A bump on the cage's top: the target the edit sculpts toward, same topology.
BUMP_HEIGHT = 0.25
TOP = 0.2


def _asset(stage_path):
    """The asset layer under a `cage_stage` shot, opened for authoring."""
    return Usd.Stage.Open(str(stage_path.with_name(stage_path.stem + ".asset.usdc")))


def _author(stage_path, prim, **attributes):
    asset = _asset(stage_path)
    mesh = UsdGeom.Mesh(asset.GetPrimAtPath(prim))
    for name, value in attributes.items():
        mesh.GetPrim().GetAttribute(name).Set(value)
    asset.GetRootLayer().Save()


def _topology(stage_path, prim) -> tuple[list[int], list[int]]:
    asset = _asset(stage_path)  # prims hold their stage only weakly
    mesh = UsdGeom.Mesh(asset.GetPrimAtPath(prim))
    return list(mesh.GetFaceVertexCountsAttr().Get()), list(mesh.GetFaceVertexIndicesAttr().Get())


def bumped() -> np.ndarray:
    points = quad_sphere(CAGE)[0].copy()
    top = points[:, 1] > TOP
    points[top, 1] += BUMP_HEIGHT * ((points[top, 1] - TOP) / (points[:, 1].max() - TOP)) ** 2
    return points


def top_faces() -> np.ndarray:
    points, quads, _ = quad_sphere(CAGE)
    return np.flatnonzero(points[quads].mean(axis=1)[:, 1] > TOP)


def test_inspect_reports_the_subdivision_description(tmp_path, capsys):
    stage, prim = cage_stage(tmp_path, CAGE)
    edge = _topology(stage, prim)[1][:2]
    _author(stage, prim, creaseIndices=Vt.IntArray(edge), creaseLengths=Vt.IntArray([2]), creaseSharpnesses=Vt.FloatArray([2.0]),
            cornerIndices=Vt.IntArray([5]), cornerSharpnesses=Vt.FloatArray([10.0]), interpolateBoundary="edgeOnly")
    assert main(["inspect", str(stage), "--json"]) == EXIT_OK
    (mesh,) = json.loads(capsys.readouterr().out)["meshes"]
    assert mesh["subdivision"] == {
        "scheme": "catmullClark", "interpolate_boundary": "edgeOnly", "face_varying_linear_interpolation": "cornersPlus1",
        "triangle_subdivision_rule": "catmullClark", "creases": 1, "crease_sharpness": [2.0], "corners": 1,
        "corner_sharpness": [10.0], "holes": 0}


def _triangle_in(stage_path, prim):
    """Split the cage's first quad into two triangles."""
    counts, indices = _topology(stage_path, prim)
    a, b, c, d = indices[:4]
    return {"faceVertexCounts": Vt.IntArray([3, 3] + counts[1:]), "faceVertexIndices": Vt.IntArray([a, b, c, a, c, d] + indices[4:])}


def _fin(stage_path, prim):
    """A third polygon on the cage's first edge (non-manifold)."""
    counts, indices = _topology(stage_path, prim)
    far = indices[10]
    return {"faceVertexCounts": Vt.IntArray(counts + [3]), "faceVertexIndices": Vt.IntArray(indices + [indices[0], indices[1], far])}


@pytest.mark.parametrize("change, expected", [
    (lambda s, p: {"subdivisionScheme": "loop"}, "subdivisionScheme loop on non-triangles"),
    (lambda s, p: {"interpolateBoundary": "none"}, "interpolateBoundary none"),
    (lambda s, p: {**_triangle_in(s, p), "triangleSubdivisionRule": "smooth"}, "triangleSubdivisionRule smooth"),
    (lambda s, p: {"creaseIndices": Vt.IntArray([0, 1, 2]), "creaseLengths": Vt.IntArray([2]),
                   "creaseSharpnesses": Vt.FloatArray([1.0])}, "creaseLengths"),
    (lambda s, p: {"creaseIndices": Vt.IntArray([0, 50]), "creaseLengths": Vt.IntArray([2]),
                   "creaseSharpnesses": Vt.FloatArray([1.0])}, "is not an edge"),
    (_fin, "non-manifold"),
], ids=["loop", "boundary-none", "smooth-triangles", "crease-lengths", "crease-off-edge", "non-manifold"])
def test_unsupported_subdivision_is_refused(tmp_path, capsys, change, expected):
    stage, prim = cage_stage(tmp_path, CAGE)
    _author(stage, prim, **change(stage, prim))
    before = folder_digest(tmp_path)
    assert main(["select", str(stage), "--faces", "0"]) == EXIT_BAD_INPUT
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and prim in err and expected in err, err
    assert folder_digest(tmp_path) == before


def rings(counts: np.ndarray, indices: np.ndarray, faces: np.ndarray, count: int) -> np.ndarray:
    """(F,) bool: `faces` and the polygons within `count` rings of them (sharing a point)."""
    polygon = np.repeat(np.arange(len(counts)), counts)
    reached = np.zeros(len(counts), dtype=bool)
    reached[faces] = True
    for _ in range(count):
        points = np.unique(indices[reached[polygon]])
        reached |= np.bincount(polygon, weights=np.isin(indices, points), minlength=len(counts)) > 0
    return reached


@pytest.fixture(scope="module")
def cage_edit(tmp_path_factory):
    folder = tmp_path_factory.mktemp("cage")
    stage, prim = cage_stage(folder, CAGE, texture=shared_data("spot", "spot_texture.png"))
    target, _ = cage_stage(folder, CAGE, name="Target", points=bumped())
    settings = folder / "tiny.toml"
    settings.write_text(settings_toml(TINY_SETTINGS, skip=("iterations",)))
    assert main(["select", str(stage), "--faces", ",".join(map(str, top_faces()))]) == EXIT_OK
    before = read_edit_input(stage, prim)
    report = folder / "report.json"
    assert main(["edit", str(stage), "--reference", str(target), "--config", str(settings), "--iterations", "10",
                 "--json", str(report)]) == EXIT_OK
    return before, read_edit_input(stage, prim), json.loads(report.read_text()), stage


def test_a_cage_edit_keeps_the_cage_and_the_kept_surface(cage_edit):
    before, after, report, _ = cage_edit
    assert np.array_equal(after.counts, before.counts) and np.array_equal(after.indices, before.indices)
    frozen = before.frozen_welded()
    assert np.array_equal(after.points[frozen].view(np.uint32), before.points[frozen].view(np.uint32))
    assert np.abs(after.points[~frozen] - before.points[~frozen]).max() > 0
    reach = rings(before.counts, before.indices, np.flatnonzero(before.selected_faces), 2)
    beyond = np.unique(before.surface.triangles[~reach[before.surface.tri_face]])
    assert np.array_equal(after.surface.points[beyond].view(np.uint32), before.surface.points[beyond].view(np.uint32))
    quality = report["quality"]
    assert quality["cage_quads"] == 1.0 and quality["cage_polygons_ratio"] == 1.0 and quality["cage_open_edges"] == 0
    assert report["faces_after"] == report["faces_before"] == len(before.counts)
    assert report["written"]["new_points"] == 0 and report["frozen_max_abs_change"] == 0.0
    assert report["written"]["creases_dropped"] == []


def test_a_cage_edit_keeps_kept_texcoords_and_charts_the_reshaped_polygons(cage_edit):
    before, after, _, _ = cage_edit
    old, new = before.primvars["st"], after.primvars["st"]
    corner = np.repeat(np.arange(len(before.counts)), before.counts)
    kept = ~before.selected_faces[corner]
    old_uv, new_uv = old.values[old.indices], new.values[new.indices]
    assert np.array_equal(new_uv[kept].view(np.uint32), old_uv[kept].view(np.uint32))
    assert (new_uv[~kept, 0] >= 1.0).all() and (new_uv[~kept, 0] <= 2.0).all(), "reshaped polygons are charted in tile 1002"


def test_the_limit_surface_is_what_is_judged(cage_edit):
    """The quality figures and the optimisation see the refined surface: the input's limit
    surface of a coarse cage has no folds, where its polygons meet at the cage's own angles."""
    before, _, report, _ = cage_edit
    assert report["quality"]["input_folded_edges"] == 0.0
    refined = refine(before.counts, before.indices, len(before.points), SubdivisionRules(), 2)
    assert report["quality"]["region_faces"] == 2 * int(np.isin(refined.quad_face, np.flatnonzero(before.selected_faces)).sum())
