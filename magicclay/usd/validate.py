"""Checks every written layer passes: our primvar sizes, pxr.UsdValidation, and UsdSkel skinning."""

from __future__ import annotations

import contextlib

import numpy as np
from pxr import Tf, Usd, UsdGeom, UsdSkel, UsdUtils, UsdValidation

from magicclay.usd.primvars import STATIC_TIME, MeshSizes, read_primvar
from magicclay.usd.skin import skinned_points


def mesh_sizes(mesh: UsdGeom.Mesh) -> MeshSizes:
    counts = mesh.GetFaceVertexCountsAttr().Get(STATIC_TIME) or []
    return MeshSizes(points=len(mesh.GetPointsAttr().Get(STATIC_TIME) or []), faces=len(counts), face_vertices=int(np.sum(counts)))


def primvar_problems(mesh: UsdGeom.Mesh) -> list[str]:
    """Every composed primvar (and `normals`, and subsets) whose size disagrees with the topology."""
    sizes = mesh_sizes(mesh)
    problems = []
    indices = np.asarray(mesh.GetFaceVertexIndicesAttr().Get(STATIC_TIME) or [], dtype=np.int64)
    if indices.size and (indices.min() < 0 or indices.max() >= sizes.points):
        problems.append(f"{mesh.GetPath()}: faceVertexIndices reach {indices.max()} but there are {sizes.points} points")
    for primvar in UsdGeom.PrimvarsAPI(mesh.GetPrim()).GetPrimvarsWithValues():
        problems += [f"{mesh.GetPath()}: {p}" for p in read_primvar(primvar).check(sizes)]
    normals = mesh.GetNormalsAttr().Get(STATIC_TIME)
    if normals is not None:
        expected = sizes.expected(mesh.GetNormalsInterpolation())
        if len(normals) != expected:
            problems.append(f"{mesh.GetPath()}: normals has {len(normals)} values, needs {expected}")
    for subset in UsdGeom.Subset.GetAllGeomSubsets(mesh):
        limit = sizes.faces if subset.GetElementTypeAttr().Get() == UsdGeom.Tokens.face else sizes.points
        indices = np.asarray(subset.GetIndicesAttr().Get(STATIC_TIME) or [], dtype=np.int64)
        if indices.size and (indices.min() < 0 or indices.max() >= limit):
            problems.append(f"{subset.GetPath()}: indices reach {indices.max()} of {limit} elements")
    return problems


# Our in-memory preview stage composes anonymous layers, which the dependency validators
# cannot resolve by design; findings about them say nothing about the files we write.
ANONYMOUS_LAYER_MARK = "anon:"


# Asset paths the dependency validators cannot resolve by design, and warn about as they go:
# our in-memory layers, and UDIM patterns (valid USD; the tiles resolve per texel lookup).
UNRESOLVABLE_BY_DESIGN = (ANONYMOUS_LAYER_MARK, "<UDIM>")


@contextlib.contextmanager
def _without_unresolvable_asset_warnings():
    """Drops the validators' warnings about `UNRESOLVABLE_BY_DESIGN` paths; any other
    diagnostic is passed on."""
    delegate = UsdUtils.CoalescingDiagnosticDelegate()
    try:
        yield
    finally:
        diagnostics = delegate.TakeUncoalescedDiagnostics()
        del delegate
        for diagnostic in diagnostics:
            if not any(mark in diagnostic.commentary for mark in UNRESOLVABLE_BY_DESIGN):
                Tf.Warn(diagnostic.commentary)


def validation_errors(stage: Usd.Stage) -> list[str]:
    """Error-level findings of every registered pxr.UsdValidation validator on the stage."""
    registry = UsdValidation.ValidationRegistry()
    validators = registry.GetOrLoadAllValidators()
    context = UsdValidation.ValidationContext(validators)
    with _without_unresolvable_asset_warnings():
        errors = context.Validate(stage)
    findings = []
    for error in errors:
        text = error.GetErrorAsString()
        if error.GetType() == UsdValidation.ValidationErrorType.Error and ANONYMOUS_LAYER_MARK not in text:
            findings.append(text)
    return sorted(set(findings))


def skinning_problems(stage: Usd.Stage, mesh_path: str) -> list[str]:
    """Empty when UsdSkel can skin the mesh at the stage's start and end times (or it is not skinned)."""
    prim = stage.GetPrimAtPath(mesh_path)
    if not UsdSkel.BindingAPI(prim).GetJointIndicesPrimvar().HasValue():
        return []
    times = sorted({stage.GetStartTimeCode(), stage.GetEndTimeCode()})
    try:
        skinned_points(stage, mesh_path, times)
    except ValueError as exc:
        return [str(exc)]
    return []


def check_mesh(stage: Usd.Stage, mesh_path: str, baseline_errors: list[str] | None = None) -> list[str]:
    """All problems of the composed mesh, ignoring validation errors already in `baseline_errors`."""
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath(mesh_path))
    baseline = set(baseline_errors or [])
    new_validation = [e for e in validation_errors(stage) if e not in baseline]
    return primvar_problems(mesh) + skinning_problems(stage, mesh_path) + new_validation
