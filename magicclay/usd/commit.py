"""`commit_edit`: bake, author, validate and save one edit as a new history layer, root layer last."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
from pxr import Sdf, Usd, UsdGeom

from magicclay.errors import OptimizationError, QualityGateError
from magicclay.mesh import SurfaceMesh
from magicclay.mesh.quality import cage_figures
from magicclay.timing import PhaseClock
from magicclay.usd.bake import Appearance, plan_bake
from magicclay.usd.history import (
    apply_edit_api,
    check_root_can_take_history,
    copy_stage_metadata,
    history_folder,
    new_edit_layer,
    next_edit_number,
    record_counts,
    save_edit,
    utc_now,
)
from magicclay.usd.primvars import STATIC_TIME
from magicclay.usd.read import EditInput
from magicclay.usd.stage import open_stage
from magicclay.usd.transfer import layout_output
from magicclay.usd.validate import check_mesh, validation_errors
from magicclay.usd.write import WriteSummary, author_edit


@dataclass
class CommittedEdit:
    edit_id: str
    number: int
    layer_path: Path
    root_path: Path
    summary: WriteSummary
    quality: dict
    frozen_max_abs_change: float


def compose_with(stage: Usd.Stage, edit_layer: Sdf.Layer) -> Usd.Stage:
    """An in-memory stage: `edit_layer` over the whole of `stage`'s root layer, metadata copied."""
    source = stage.GetRootLayer()
    root = Sdf.Layer.CreateAnonymous("magicclay-preview.usda")
    copy_stage_metadata(stage, root)
    root.subLayerPaths = [edit_layer.identifier, source.identifier]
    composed = Usd.Stage.Open(root)
    composed.SetEditTarget(edit_layer)
    return composed


def commit_edit(
    stage: Usd.Stage | Path,
    edit_input: EditInput,
    mesh: SurfaceMesh,
    provenance: dict,
    label: str,
    output: Path | None = None,
    appearance: Appearance | None = None,
    quality: dict | None = None,
    gate: Callable[[dict], dict[str, str]] | None = None,
    quality_faces: dict[str, list[int]] | None = None,
    clock: PhaseClock | None = None,
) -> CommittedEdit:
    """Write `mesh` as the next edit of `stage` (the open stage the input was read from, or its
    path), or of a new shot layer `output`.

    With `appearance`, baked textures are written beside the edit layer before it is saved.
    `quality` (the geometry figures) joins the bake's texture figures in the layer's provenance;
    `gate` (e.g. `QualityConfig.judge`) maps the figures to {figure: line} for the figures out of
    bounds; any raises QualityGateError before anything is written, naming the input polygons
    that hold the faces `quality_faces` (figure -> triangles of the input's surface, as
    `MeshQuality.faces`) flags for the failed figures. `clock` takes the seconds of the output
    layout, the bake (the new faces' UV charts, then their texels), the authoring, the
    validation and the writing.
    """
    clock = clock or PhaseClock()
    stage = stage if isinstance(stage, Usd.Stage) else open_stage(stage)
    check_root_can_take_history(stage, edit_input.prim_path, output)
    root_path = output if output is not None else Path(stage.GetRootLayer().realPath)
    number = next_edit_number(stage.GetRootLayer(), history_folder(root_path))
    provenance = {**provenance, "date": provenance.get("date") or utc_now()}
    edit_id, edit_layer = new_edit_layer(number, label, provenance)
    composed = compose_with(stage, edit_layer)
    with clock("layout"):
        layout = layout_output(edit_input, mesh)
    with clock("bake"):
        bake = plan_bake(composed, edit_input, layout, appearance, edit_id) if appearance is not None else None
    with clock("author"):
        summary = author_edit(composed, edit_input, mesh, layout, bake=bake)
    figures = {**(quality or {}), **(bake.figures if bake is not None else {}), **_cage_figures(edit_input, layout)}
    failures = gate(figures) if gate is not None else {}
    if failures:
        faces = {name: _polygons(edit_input, ids) for name, ids in (quality_faces or {}).items() if name in failures}
        where = "".join(f"; {name} faces {_listed(ids)}" for name, ids in faces.items())
        raise QualityGateError(f"{edit_input.prim_path}: the edit fails the quality gate: {'; '.join(failures.values())} "
                               f"(nothing written; bounds in [quality], gate = false turns the gate off{where})", figures, faces)
    record_counts(edit_layer, {"faces_after": summary.faces, "points_after": summary.points, "quality": figures})
    apply_edit_api(composed.GetPrimAtPath(edit_input.prim_path), edit_id, number, provenance)
    with clock("validate"):
        problems = check_mesh(composed, edit_input.prim_path, baseline_errors=validation_errors(stage))
        if problems:
            raise OptimizationError(f"{edit_input.prim_path}: the written edit does not validate: {problems[0]}")
        frozen_change = frozen_points_change(composed, edit_input)
    with clock("write"):
        if bake is not None:
            bake.write(history_folder(root_path))
        layer_path, root_path = save_edit(stage, edit_layer, edit_id, output, comment=f"magicclay-usd {edit_id}")
    return CommittedEdit(edit_id=edit_id, number=number, layer_path=layer_path, root_path=root_path, summary=summary,
                         quality=figures, frozen_max_abs_change=frozen_change)


# Polygon ids a gate refusal names in its one line (all of them go to the --json report).
LISTED_FACES = 8


def _polygons(edit_input: EditInput, triangles: list[int]) -> list[int]:
    """The input polygons holding the given triangles of its surface."""
    return np.unique(edit_input.surface.tri_face[np.asarray(triangles, dtype=np.int64)]).tolist()


def _listed(ids: list[int]) -> str:
    shown = ", ".join(str(i) for i in ids[:LISTED_FACES])
    return shown + (f" and {len(ids) - LISTED_FACES} more" if len(ids) > LISTED_FACES else "")


def _cage_figures(edit_input: EditInput, layout) -> dict:
    """A subdivision cage's quad share, extraordinary points and polygon count in the region."""
    if not edit_input.subdivided:
        return {}
    region = edit_input.selected_faces[layout.face_source]
    return cage_figures(layout.counts, layout.indices, region, edit_input.counts, edit_input.indices, edit_input.selected_faces)


def frozen_points_change(stage: Usd.Stage, edit_input: EditInput) -> float:
    """max |Δ| over the input's frozen points between `stage` and the input: 0.0 for any edit.
    Measured on the composed stage that is saved (the edit layer is binary usdc: floats
    round-trip exactly)."""
    points = np.asarray(UsdGeom.Mesh(stage.GetPrimAtPath(edit_input.prim_path)).GetPointsAttr().Get(STATIC_TIME), dtype=np.float64)
    frozen = edit_input.frozen_welded()[edit_input.point_to_welded]
    return float(np.abs(points[: len(frozen)][frozen] - edit_input.points[frozen].astype(np.float64)).max(initial=0.0))
