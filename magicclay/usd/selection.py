"""Reading and authoring the region to edit as GeomSubsets (or a vertex primvar mask)."""

from __future__ import annotations

import re

import numpy as np
from pxr import Usd, UsdGeom, Vt

from magicclay.errors import InputError
from magicclay.usd.primvars import STATIC_TIME

SELECTION_FAMILY = "magicclay:selection"
SELECTION_NAME = "magicclay_selection"
MASK_THRESHOLD = 0.5


def parse_index_list(text: str, option: str) -> np.ndarray:
    """'1,2,5-9' -> sorted unique int64 indices; errors name `option`."""
    indices: list[int] = []
    for token in filter(None, (t.strip() for t in text.split(","))):
        match = re.fullmatch(r"(\d+)(?:-(\d+))?", token)
        if not match:
            raise InputError(f"{option} {text!r}: {token!r} is not an index or a range like 5-9")
        start = int(match.group(1))
        stop = int(match.group(2)) if match.group(2) is not None else start
        if stop < start:
            raise InputError(f"{option} {text!r}: range {token!r} runs backwards")
        indices.extend(range(start, stop + 1))
    if not indices:
        raise InputError(f"{option}: empty index list")
    return np.unique(np.asarray(indices, dtype=np.int64))


def faces_from_points(point_mask: np.ndarray, counts: np.ndarray, indices: np.ndarray) -> np.ndarray:
    """A face is selected when every one of its points is (the ring of the selection stays frozen)."""
    face_of_corner = np.repeat(np.arange(counts.size), counts)
    unselected_corners = np.bincount(face_of_corner, weights=~point_mask[indices], minlength=counts.size)
    return unselected_corners == 0


def read_selection(mesh: UsdGeom.Mesh, name: str | None, counts: np.ndarray, indices: np.ndarray, num_points: int) -> np.ndarray:
    """Selected faces as a bool mask over the mesh's faces.

    `name`: a GeomSubset (face or point) or a vertex primvar; None means every subset of
    family magicclay:selection.
    """
    where = str(mesh.GetPath())
    subsets = UsdGeom.Subset.GetAllGeomSubsets(mesh)
    if name is None:
        chosen = [s for s in subsets if s.GetFamilyNameAttr().Get() == SELECTION_FAMILY]
        if not chosen:
            raise InputError(f"{where}: no selection subset (family {SELECTION_FAMILY}); author one with `magicclay-usd select` or pass --selection")
    else:
        chosen = [s for s in subsets if s.GetPrim().GetName() == name]
        if not chosen:
            return _faces_from_primvar(mesh, name, counts, indices, num_points)
    selected = np.zeros(counts.size, dtype=bool)
    for subset in chosen:
        selected |= _subset_faces(subset, counts, indices, num_points)
    if not selected.any():
        raise InputError(f"{where}: the selection {name or SELECTION_FAMILY} selects no face")
    return selected


def _subset_faces(subset: UsdGeom.Subset, counts: np.ndarray, indices: np.ndarray, num_points: int) -> np.ndarray:
    element = subset.GetElementTypeAttr().Get()
    members = np.asarray(subset.GetIndicesAttr().Get(STATIC_TIME) or [], dtype=np.int64)
    limit = counts.size if element == UsdGeom.Tokens.face else num_points
    if members.size and (members.min() < 0 or members.max() >= limit):
        raise InputError(f"{subset.GetPath()}: index {members.max()} out of range for {limit} {element}s")
    mask = np.zeros(limit, dtype=bool)
    mask[members] = True
    if element == UsdGeom.Tokens.face:
        return mask
    if element == UsdGeom.Tokens.point:
        return faces_from_points(mask, counts, indices)
    raise InputError(f"{subset.GetPath()}: elementType {element!r} cannot select a region (use face or point)")


def _faces_from_primvar(mesh: UsdGeom.Mesh, name: str, counts, indices, num_points) -> np.ndarray:
    primvar = UsdGeom.PrimvarsAPI(mesh.GetPrim()).GetPrimvar(name)
    if not primvar or not primvar.HasValue():
        raise InputError(f"{mesh.GetPath()}: --selection {name!r} is neither a GeomSubset nor a primvar of this mesh")
    if primvar.GetInterpolation() not in (UsdGeom.Tokens.vertex, UsdGeom.Tokens.varying):
        raise InputError(f"{primvar.GetAttr().GetPath()}: a selection mask must have vertex interpolation")
    values = np.asarray(primvar.ComputeFlattened(STATIC_TIME), dtype=np.float64).reshape(num_points, -1)[:, 0]
    selected = faces_from_points(values > MASK_THRESHOLD, counts, indices)
    if not selected.any():
        raise InputError(f"{primvar.GetAttr().GetPath()}: the mask selects no whole face")
    return selected


def author_selection(
    stage: Usd.Stage, mesh_path: str, faces: np.ndarray, layer=None, name: str = SELECTION_NAME
) -> UsdGeom.Subset:
    """Author a face subset of family magicclay:selection on `mesh_path` in `layer` (default: root)."""
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath(mesh_path))
    with Usd.EditContext(stage, layer or stage.GetRootLayer()):
        subset = UsdGeom.Subset.Define(stage, mesh.GetPath().AppendChild(name))
        subset.CreateElementTypeAttr(UsdGeom.Tokens.face)
        subset.CreateFamilyNameAttr(SELECTION_FAMILY)
        subset.CreateIndicesAttr(Vt.IntArray.FromNumpy(faces.astype(np.int32)))
        UsdGeom.Subset.SetFamilyType(mesh, SELECTION_FAMILY, UsdGeom.Tokens.unrestricted)
    return subset


def faces_in_sphere(points: np.ndarray, counts: np.ndarray, indices: np.ndarray, centre: np.ndarray, radius: float) -> np.ndarray:
    """Faces whose centroid lies inside the sphere, as sorted face indices."""
    face_of_corner = np.repeat(np.arange(counts.size), counts)
    sums = np.zeros((counts.size, 3))
    np.add.at(sums, face_of_corner, points[indices].astype(np.float64))
    centroids = sums / counts[:, None]
    return np.flatnonzero(np.linalg.norm(centroids - centre, axis=1) <= radius)
