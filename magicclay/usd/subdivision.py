"""A mesh's subdivision description as USD authors it, read into `SubdivisionRules`.

`subdivisionScheme` falls back to catmullClark: a mesh that does not author `none` is a
subdivision surface. What the edit supports is checked here, once, with one line naming the
prim and the attribute (docs/usd.md, "Subdivision surfaces").
"""

from __future__ import annotations

import numpy as np
from pxr import UsdGeom

from magicclay.errors import InputError
from magicclay.mesh.subdivision import (
    BOUNDARY_NONE,
    CATMULL_CLARK,
    FACE_VARYING,
    INFINITE_SHARPNESS,
    LOOP,
    NONE,
    SubdivisionRules,
    TopologyError,
    check_cage,
)
from magicclay.usd.primvars import STATIC_TIME


def read_subdivision(mesh: UsdGeom.Mesh, counts: np.ndarray, indices: np.ndarray, num_points: int) -> SubdivisionRules:
    """The subdivision rules of `mesh` (its polygons `counts`, `indices` over `num_points`
    points); raises InputError for a description the edit does not support or a cage that
    cannot be subdivided."""
    where = str(mesh.GetPath())
    scheme = str(mesh.GetSubdivisionSchemeAttr().Get(STATIC_TIME))
    rules = SubdivisionRules(
        scheme=scheme,
        interpolate_boundary=str(mesh.GetInterpolateBoundaryAttr().Get(STATIC_TIME)),
        face_varying=str(mesh.GetFaceVaryingLinearInterpolationAttr().Get(STATIC_TIME)),
        triangle_rule=str(mesh.GetTriangleSubdivisionRuleAttr().Get(STATIC_TIME)),
        **_creases(mesh, where, num_points),
        **_corners(mesh, where, num_points),
        holes=_holes(mesh, where, len(counts)),
    )
    if scheme == NONE:
        return rules
    _check_supported(rules, where, counts)
    try:
        check_cage(counts, indices, num_points, rules)
    except TopologyError as error:
        raise InputError(f"{where}: cannot subdivide: {error}") from None
    return rules


def _check_supported(rules: SubdivisionRules, where: str, counts: np.ndarray) -> None:
    if rules.scheme == LOOP:
        kind = "on non-triangles (Loop subdivides triangles only)" if (counts != 3).any() else "(not supported yet)"
        raise InputError(f"{where}: subdivisionScheme loop {kind}; catmullClark, bilinear and none are supported")
    if rules.interpolate_boundary == BOUNDARY_NONE:
        raise InputError(f"{where}: interpolateBoundary none (boundary faces left out of the surface) is not supported; "
                         "edgeOnly and edgeAndCorner are")
    if rules.face_varying not in FACE_VARYING:
        raise InputError(f"{where}: faceVaryingLinearInterpolation {rules.face_varying!r} is not one of {', '.join(FACE_VARYING)}")
    if rules.scheme == CATMULL_CLARK and rules.triangle_rule != CATMULL_CLARK and (counts == 3).any():
        raise InputError(f"{where}: triangleSubdivisionRule {rules.triangle_rule} on a mesh with triangles is not supported; "
                         "catmullClark is")


def _array(attribute, dtype) -> np.ndarray:
    value = attribute.Get(STATIC_TIME) if attribute else None
    return np.asarray(value if value is not None else [], dtype=dtype)


def _creases(mesh: UsdGeom.Mesh, where: str, num_points: int) -> dict:
    """crease_edges (K, 2) and crease_sharpness (K,) from creaseIndices, creaseLengths (one
    chain of points each) and creaseSharpnesses (one per crease or one per crease edge)."""
    indices = _array(mesh.GetCreaseIndicesAttr(), np.int64)
    lengths = _array(mesh.GetCreaseLengthsAttr(), np.int64)
    sharpness = _array(mesh.GetCreaseSharpnessesAttr(), np.float64)
    if lengths.sum() != len(indices) or (lengths < 2).any():
        raise InputError(f"{where}: creaseLengths (sum {int(lengths.sum())}, each at least 2) do not match "
                         f"{len(indices)} creaseIndices")
    if len(indices) and (indices.min() < 0 or indices.max() >= num_points):
        raise InputError(f"{where}: creaseIndices reach point {int(indices.max())} of {num_points}")
    starts = np.cumsum(lengths) - lengths
    chain = np.repeat(np.arange(len(lengths)), lengths - 1)
    first = np.concatenate([np.arange(s, s + n - 1) for s, n in zip(starts, lengths)]) if len(lengths) else np.zeros(0, np.int64)
    edges = np.stack([indices[first], indices[first + 1]], axis=1) if len(first) else np.zeros((0, 2), np.int64)
    if len(sharpness) == len(lengths):
        per_edge = sharpness[chain]
    elif len(sharpness) == len(edges):
        per_edge = sharpness
    else:
        raise InputError(f"{where}: {len(sharpness)} creaseSharpnesses for {len(lengths)} creases of {len(edges)} edges "
                         "(one per crease or one per edge)")
    return {"crease_edges": edges, "crease_sharpness": np.minimum(per_edge, INFINITE_SHARPNESS)}


def _corners(mesh: UsdGeom.Mesh, where: str, num_points: int) -> dict:
    indices = _array(mesh.GetCornerIndicesAttr(), np.int64)
    sharpness = _array(mesh.GetCornerSharpnessesAttr(), np.float64)
    if len(indices) != len(sharpness):
        raise InputError(f"{where}: {len(indices)} cornerIndices but {len(sharpness)} cornerSharpnesses")
    if len(indices) and (indices.min() < 0 or indices.max() >= num_points):
        raise InputError(f"{where}: cornerIndices reach point {int(indices.max())} of {num_points}")
    return {"corners": indices, "corner_sharpness": np.minimum(sharpness, INFINITE_SHARPNESS)}


def _holes(mesh: UsdGeom.Mesh, where: str, num_faces: int) -> np.ndarray:
    holes = _array(mesh.GetHoleIndicesAttr(), np.int64)
    if len(holes) and (holes.min() < 0 or holes.max() >= num_faces):
        raise InputError(f"{where}: holeIndices reach face {int(holes.max())} of {num_faces}")
    return holes


def describe(rules: SubdivisionRules) -> dict:
    """The rules as `inspect` reports them."""
    return {
        "scheme": rules.scheme,
        "interpolate_boundary": rules.interpolate_boundary,
        "face_varying_linear_interpolation": rules.face_varying,
        "triangle_subdivision_rule": rules.triangle_rule,
        "creases": int(len(rules.crease_edges)),
        "crease_sharpness": sorted({float(s) for s in rules.crease_sharpness}),
        "corners": int(len(rules.corners)),
        "corner_sharpness": sorted({float(s) for s in rules.corner_sharpness}),
        "holes": int(len(rules.holes)),
    }
