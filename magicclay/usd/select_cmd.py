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
from magicclay.usd.read import read_edit_input
from magicclay.usd.selection import author_selection, faces_from_points
from magicclay.usd.stage import export_layer, open_layer, open_stage

SELECTION_LAYER_PATTERN = re.compile(r"selection-(\d{4})\.usda$")


def select_faces(stage_path: Path, prim_path: str | None, faces: np.ndarray | None = None,
                 points: np.ndarray | None = None, layer_path: Path | None = None) -> tuple[Path, str, int]:
    """Author the selection of `faces` (or of the faces spanned by `points`); returns (layer, prim, count).

    Target layer: `layer_path` if given; the root layer when it defines the mesh itself (a plain
    asset file); otherwise a new `<stem>.magicclay/selection-NNNN.usda` at the strongest sublayer
    position, so it beats earlier edits and later edits beat it.
    """
    stage = open_stage(stage_path)
    edit_input = read_edit_input(stage, prim_path, require_selection=False)
    num_faces, num_points = len(edit_input.counts), len(edit_input.points)
    if points is not None:
        _check_range(points, num_points, "--points", "points")
        mask = np.zeros(num_points, dtype=bool)
        mask[points] = True
        faces = np.flatnonzero(faces_from_points(mask, edit_input.counts, edit_input.indices))
    _check_range(faces, num_faces, "--faces", "faces")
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
