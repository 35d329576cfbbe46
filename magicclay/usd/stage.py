"""Opening stages and finding the mesh to edit, with one-line errors that name the culprit."""

from __future__ import annotations

from pathlib import Path

from pxr import Sdf, Tf, Usd, UsdGeom

from magicclay.atomic import replace_file, temporary_path
from magicclay.errors import InputError

STAGE_SUFFIXES = (".usd", ".usda", ".usdc", ".usdz")


def open_stage(path: str | Path) -> Usd.Stage:
    """Open a stage read-only-in-spirit: nothing here authors anything."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: no such file")
    if path.is_dir():
        raise InputError(f"{path}: is a folder, not a USD stage")
    try:
        stage = Usd.Stage.Open(str(path))
    except Tf.ErrorException:
        raise InputError(f"{path}: not a USD stage usd-core can open") from None
    if stage is None:
        raise InputError(f"{path}: not a USD stage usd-core can open")
    return stage


def open_layer(path: str | Path) -> Sdf.Layer | None:
    """The layer at `path`, or None where there is none or usd-core cannot read it."""
    try:
        return Sdf.Layer.FindOrOpen(str(path))
    except Tf.ErrorException:
        return None


def export_layer(layer: Sdf.Layer, final: Path, comment: str = "") -> None:
    """Write `layer` to `final` through a temporary file and a rename (keeping the mode of a file it replaces)."""
    with temporary_path(final) as temp:
        if not layer.Export(str(temp), comment=comment):
            raise OSError(f"{final}: could not write layer")
        replace_file(temp, final)


def list_meshes(stage: Usd.Stage) -> list[Usd.Prim]:
    """Every active, non-instance-proxy mesh prim."""
    return [prim for prim in stage.Traverse() if prim.IsA(UsdGeom.Mesh)]


def find_mesh(stage: Usd.Stage, prim_path: str | None = None, option: str = "--prim") -> UsdGeom.Mesh:
    """The mesh to edit: `prim_path`, else the only mesh (under the default prim if there is one);
    errors name the `option` that picks it."""
    where = stage.GetRootLayer().identifier
    if prim_path:
        return _mesh_at(stage, prim_path, where, option)
    meshes = list_meshes(stage)
    default_prim = stage.GetDefaultPrim()
    if len(meshes) > 1 and default_prim:
        under_default = [m for m in meshes if m.GetPath().HasPrefix(default_prim.GetPath())]
        meshes = under_default or meshes
    if not meshes:
        raise InputError(f"{where}: no mesh prim on the stage")
    if len(meshes) > 1:
        names = ", ".join(str(m.GetPath()) for m in meshes[:10])
        raise InputError(f"{where}: {len(meshes)} meshes, pass {option} with one of: {names}")
    return UsdGeom.Mesh(meshes[0])


def _mesh_at(stage: Usd.Stage, prim_path: str, where: str, option: str) -> UsdGeom.Mesh:
    if not Sdf.Path.IsValidPathString(prim_path) or not Sdf.Path(prim_path).IsAbsolutePath():
        raise InputError(f"{option} {prim_path!r}: not an absolute prim path")
    prim = stage.GetPrimAtPath(prim_path)
    if not prim:
        raise InputError(f"{where}: no prim at {prim_path}")
    if prim.IsInstanceProxy():
        raise InputError(f"{where}: {prim_path} is an instance proxy; edit the prototype or make the instance editable")
    if not prim.IsA(UsdGeom.Mesh):
        raise InputError(f"{where}: {prim_path} is a {prim.GetTypeName() or 'typeless prim'}, not a Mesh")
    return UsdGeom.Mesh(prim)

