"""Authoring a selection: which layer it goes to, so that later edit layers stay stronger."""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np
from pxr import Sdf, Usd

from magicclay.atomic import check_writable_file, check_writable_folder
from magicclay.errors import InputError
from magicclay.usd.history import check_layer_suffix, has_opinions_on, history_folder
from magicclay.usd.read import EditInput, read_edit_input
from magicclay.usd.selection import author_selection, faces_from_points, faces_in_sphere, read_selection
from magicclay.usd.stage import export_layer, find_mesh, open_layer, open_stage

SELECTION_LAYER_PATTERN = re.compile(r"selection-(\d{4})\.usda$")


def select_faces(stage_path: Path, prim_path: str | None, faces: np.ndarray | None = None,
                 points: np.ndarray | None = None, layer_path: Path | None = None, *,
                 sphere: tuple[float, float, float, float] | None = None, from_subset: str | None = None) -> tuple[Path, str, int]:
    """Author the selection of `faces`, of the faces spanned by `points`, of the faces whose
    centroid lies inside `sphere` (x, y, z, radius in the mesh's local space) or of the faces of
    the GeomSubset `from_subset`; returns (layer, prim, count).

    Target layer: `layer_path` if given; the root layer when it defines the mesh itself (a plain
    asset file); otherwise a new `<stem>.magicclay/selection-NNNN.usda` at the strongest sublayer
    position, so it beats earlier edits and later edits beat it.
    """
    stage = open_stage(stage_path)
    edit_input = read_edit_input(stage, prim_path, require_selection=False)
    faces = _chosen_faces(stage, edit_input, faces, points, sphere, from_subset)
    _check_range(faces, len(edit_input.counts), "--faces", "faces")
    if faces.size == 0:
        raise InputError(f"{edit_input.prim_path}: the selection is empty")
    root = stage.GetRootLayer()
    root_path = Path(root.realPath)
    check_writable_folder(root_path.parent, "stage")
    check_writable_file(root_path, "the root layer")
    if layer_path is not None:
        check_writable_folder(layer_path.parent, "--layer")
        check_writable_file(layer_path, "--layer")
        target, new_sublayer = _open_or_create(layer_path), layer_path
    elif (spec := root.GetPrimAtPath(edit_input.prim_path)) and has_opinions_on(spec):
        target, new_sublayer = root, None
    else:
        new_sublayer = _next_selection_layer(root_path)
        target = Sdf.Layer.CreateAnonymous(new_sublayer.name)
    if new_sublayer is not None and not _in_layer_stack(stage, new_sublayer):
        root.subLayerPaths.insert(0, target.identifier)
    author_selection(stage, edit_input.prim_path, faces, layer=target)
    final_path = new_sublayer or root_path
    if target is not root:
        export_layer(target, final_path)
        relative = os.path.relpath(final_path, root_path.parent)
        root.subLayerPaths = [relative if p == target.identifier else p for p in root.subLayerPaths]
    export_layer(root, root_path, comment="magicclay-usd select")
    return final_path, edit_input.prim_path, int(faces.size)


def _chosen_faces(stage: Usd.Stage, edit_input: EditInput, faces: np.ndarray | None, points: np.ndarray | None,
                  sphere: tuple[float, float, float, float] | None, from_subset: str | None) -> np.ndarray:
    """The face indices that one of `select_faces`'s ways of choosing names."""
    counts, indices = edit_input.counts, edit_input.indices
    if points is not None:
        _check_range(points, len(edit_input.points), "--points", "points")
        mask = np.zeros(len(edit_input.points), dtype=bool)
        mask[points] = True
        return np.flatnonzero(faces_from_points(mask, counts, indices))
    if sphere is not None:
        return faces_in_sphere(edit_input.points, counts, indices, np.array(sphere[:3]), sphere[3])
    if from_subset is not None:
        mesh = find_mesh(stage, edit_input.prim_path)
        return np.flatnonzero(read_selection(mesh, from_subset, counts, indices, len(edit_input.points)))
    return faces


def _check_range(values: np.ndarray, limit: int, option: str, noun: str) -> None:
    if values.size and values.max() >= limit:
        raise InputError(f"{option}: index {int(values.max())} out of range, the mesh has {limit} {noun}")


def _next_selection_layer(root_path: Path) -> Path:
    folder = history_folder(root_path)
    check_writable_folder(folder, "history")
    taken = [int(m.group(1)) for m in (SELECTION_LAYER_PATTERN.match(p.name) for p in folder.glob("selection-*.usda")) if m] if folder.exists() else []
    return folder / f"selection-{max(taken, default=0) + 1:04d}.usda"


def _open_or_create(path: Path) -> Sdf.Layer:
    check_layer_suffix(path, "--layer")
    if not path.exists():
        return Sdf.Layer.CreateAnonymous(path.name)
    layer = open_layer(path)
    if layer is None:
        raise InputError(f"--layer {path}: not a USD layer")
    return layer


def _in_layer_stack(stage: Usd.Stage, path: Path) -> bool:
    wanted = os.path.realpath(path)
    return any(layer.realPath and os.path.realpath(layer.realPath) == wanted for layer in stage.GetLayerStack())
