"""`magicclay-usd inspect`: what a stage holds, as a dict ready for JSON or a text table."""

from __future__ import annotations

import numpy as np
import torch
from pxr import Usd, UsdGeom

from magicclay.errors import InputError
from magicclay.mesh.weld import edge_statistics
from magicclay.usd.history import list_edits
from magicclay.usd.read import read_edit_input
from magicclay.usd.selection import SELECTION_FAMILY
from magicclay.usd.stage import list_meshes
from magicclay.usd.subdivision import describe
from magicclay.usd.validate import primvar_problems, validation_errors


def inspect_stage(stage: Usd.Stage) -> dict:
    return {
        "stage": stage.GetRootLayer().identifier,
        "up_axis": str(UsdGeom.GetStageUpAxis(stage)),
        "meters_per_unit": UsdGeom.GetStageMetersPerUnit(stage),
        "default_prim": str(stage.GetDefaultPrim().GetPath()) if stage.GetDefaultPrim() else None,
        "time_codes": [stage.GetStartTimeCode(), stage.GetEndTimeCode()],
        "meshes": [inspect_mesh(stage, prim) for prim in list_meshes(stage)],
        "history": [r.to_json() for r in list_edits(stage.GetRootLayer())],
        "validation_errors": validation_errors(stage),
    }


def inspect_mesh(stage: Usd.Stage, prim: Usd.Prim) -> dict:
    mesh = UsdGeom.Mesh(prim)
    report = {"path": str(prim.GetPath())}
    try:
        edit_input = read_edit_input(stage, str(prim.GetPath()), require_selection=False)
    except InputError as exc:
        return {**report, "error": str(exc)}
    welded_triangles = torch.from_numpy(edit_input.point_to_welded[edit_input.triangles])
    selection = [s for s in edit_input.subsets if s.family == SELECTION_FAMILY]
    selected_faces = np.unique(np.concatenate([s.indices for s in selection])) if selection else np.zeros(0)
    skin = edit_input.skin
    return {
        **report,
        "points": len(edit_input.points),
        "faces": len(edit_input.counts),
        "triangles": len(edit_input.triangles),
        "face_sizes": sorted(int(c) for c in np.unique(edit_input.counts)),
        "welded_vertices": len(edit_input.welded_points),
        **{k: v for k, v in edge_statistics(welded_triangles).items() if k != "edges"},
        "primvars": [
            {
                "name": pv.name,
                "type": str(pv.type_name),
                "interpolation": pv.interpolation,
                "element_size": pv.element_size,
                "values": int(len(pv.values)),
                "indexed": pv.is_indexed,
            }
            for pv in edit_input.primvars.values()
        ],
        "skinning": None if skin is None else {"skeleton": skin.skeleton_path, "joints": len(skin.joints), "influences": skin.influences},
        "blend_shapes": [s.path for s in edit_input.blend_shapes],
        "subsets": [{"name": s.name, "element_type": s.element_type, "family": s.family, "count": int(len(s.indices))} for s in edit_input.subsets],
        "selected_faces": int(len(selected_faces)),
        "subdivision": describe(edit_input.subdivision),
        "material": edit_input.material_binding,
        "primvar_problems": primvar_problems(mesh),
    }


def format_report(report: dict) -> str:
    lines = [
        f"stage {report['stage']}  upAxis {report['up_axis']}  metersPerUnit {report['meters_per_unit']}  defaultPrim {report['default_prim']}",
        f"time codes {report['time_codes'][0]}..{report['time_codes'][1]}  edits in history: {len(report['history'])}",
    ]
    for mesh in report["meshes"]:
        lines.append(f"mesh {mesh['path']}")
        if "error" in mesh:
            lines.append(f"  unreadable: {mesh['error']}")
            continue
        lines.append(
            f"  {mesh['points']} points, {mesh['faces']} faces (sizes {mesh['face_sizes']}), {mesh['triangles']} triangles, "
            f"{mesh['welded_vertices']} welded vertices, {mesh['boundary_edges']} boundary / {mesh['non_manifold_edges']} non-manifold edges"
        )
        for pv in mesh["primvars"]:
            indexed = ", indexed" if pv["indexed"] else ""
            lines.append(f"  primvar {pv['name']}: {pv['type']} {pv['interpolation']} x{pv['element_size']}, {pv['values']} values{indexed}")
        if mesh["skinning"]:
            s = mesh["skinning"]
            lines.append(f"  skinned to {s['skeleton']}: {s['joints']} joints, {s['influences']} influences per point")
        for shape in mesh["blend_shapes"]:
            lines.append(f"  blend shape {shape}")
        for subset in mesh["subsets"]:
            lines.append(f"  subset {subset['name']} ({subset['element_type']}, family {subset['family'] or '-'}): {subset['count']}")
        lines.append(f"  selected faces: {mesh['selected_faces']}  material: {mesh['material']}")
        lines.append(f"  subdivision: {format_subdivision(mesh['subdivision'])}")
        lines += [f"  problem: {p}" for p in mesh["primvar_problems"]]
    lines += [f"validation: {e}" for e in report["validation_errors"]] or ["validation: no errors"]
    return "\n".join(lines)


def format_subdivision(described: dict) -> str:
    if described["scheme"] == "none":
        return "none (the polygons are the surface)"
    parts = [described["scheme"], f"interpolateBoundary {described['interpolate_boundary']}",
             f"faceVaryingLinearInterpolation {described['face_varying_linear_interpolation']}",
             f"triangleSubdivisionRule {described['triangle_subdivision_rule']}"]
    if described["creases"]:
        parts.append(f"{described['creases']} crease edges (sharpness {', '.join(f'{s:g}' for s in described['crease_sharpness'])})")
    if described["corners"]:
        parts.append(f"{described['corners']} corners (sharpness {', '.join(f'{s:g}' for s in described['corner_sharpness'])})")
    if described["holes"]:
        parts.append(f"{described['holes']} holes")
    return ", ".join(parts)
