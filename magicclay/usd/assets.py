"""Building stages from plain meshes: the bundled Spot example, OBJ imports, primitives.

A built stage is a shot layer `NAME.usda` that sublayers the asset `NAME.asset.usdc`, so edit
layers inserted into the shot's sublayers are stronger than the asset.
"""

from __future__ import annotations

import os
import shutil
from importlib import resources
from pathlib import Path

import numpy as np
import torch
import trimesh
from pxr import Sdf, Usd, UsdGeom, UsdShade, Vt

from magicclay.errors import InputError
from magicclay.mesh.weld import weld
from magicclay.usd.primvars import vt_int_array
from magicclay.usd.stage import export_layer

MESH_NAME = "Mesh"
TEXTURE_PRIMVAR = "st"


def bundled_spot() -> tuple[Path, Path]:
    """(obj, texture) of the CC0 Spot model shipped in the package."""
    folder = resources.files("magicclay") / "data" / "spot"
    return Path(str(folder / "spot_triangulated.obj")), Path(str(folder / "spot_texture.png"))


def load_obj(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """(points (N,3) float32 welded, faces (F,3) int64, corner uvs (F,3,2) float32 or None).

    trimesh splits vertices at UV seams (with maintain_order it would drop the seams instead).
    """
    try:
        loaded = trimesh.load(str(path), process=False, force="mesh")
    except (ValueError, OSError) as exc:
        raise InputError(f"{path}: cannot read mesh ({exc})") from None
    vertices = torch.from_numpy(np.asarray(loaded.vertices, dtype=np.float32))
    faces = torch.from_numpy(np.asarray(loaded.faces, dtype=np.int64))
    points, welded_faces, _ = weld(vertices, faces)
    uv = getattr(loaded.visual, "uv", None)
    corner_uv = np.asarray(uv, dtype=np.float32)[faces.numpy()] if uv is not None else None
    return points.numpy(), welded_faces.numpy(), corner_uv


def define_mesh(stage: Usd.Stage, path: str, points: np.ndarray, faces: np.ndarray, corner_uv: np.ndarray | None) -> UsdGeom.Mesh:
    """A triangle mesh prim; UVs become an indexed faceVarying `st` primvar."""
    mesh = UsdGeom.Mesh.Define(stage, path)
    mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(points, dtype=np.float32)))
    mesh.CreateFaceVertexCountsAttr(vt_int_array(np.full(len(faces), 3)))
    mesh.CreateFaceVertexIndicesAttr(vt_int_array(faces.ravel()))
    mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    mesh.CreateExtentAttr(UsdGeom.PointBased.ComputeExtent(mesh.GetPointsAttr().Get()))
    if corner_uv is not None:
        values, indices = np.unique(corner_uv.reshape(-1, 2), axis=0, return_inverse=True)
        primvar = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar(TEXTURE_PRIMVAR, Sdf.ValueTypeNames.TexCoord2fArray, UsdGeom.Tokens.faceVarying)
        primvar.Set(Vt.Vec2fArray.FromNumpy(np.ascontiguousarray(values, dtype=np.float32)))
        primvar.SetIndices(vt_int_array(indices.ravel()))
    return mesh


def define_textured_material(stage: Usd.Stage, path: str, texture: str) -> UsdShade.Material:
    """UsdPreviewSurface with diffuseColor from an sRGB UsdUVTexture read through `st`."""
    material = UsdShade.Material.Define(stage, path)
    surface = UsdShade.Shader.Define(stage, f"{path}/PreviewSurface")
    surface.CreateIdAttr("UsdPreviewSurface")
    reader = UsdShade.Shader.Define(stage, f"{path}/StReader")
    reader.CreateIdAttr("UsdPrimvarReader_float2")
    reader.CreateInput("varname", Sdf.ValueTypeNames.String).Set(TEXTURE_PRIMVAR)
    image = UsdShade.Shader.Define(stage, f"{path}/DiffuseTexture")
    image.CreateIdAttr("UsdUVTexture")
    image.CreateInput("file", Sdf.ValueTypeNames.Asset).Set(texture)
    image.CreateInput("sourceColorSpace", Sdf.ValueTypeNames.Token).Set("sRGB")
    image.CreateInput("st", Sdf.ValueTypeNames.Float2).ConnectToSource(reader.ConnectableAPI(), "result")
    image.CreateOutput("rgb", Sdf.ValueTypeNames.Float3)
    surface.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).ConnectToSource(image.ConnectableAPI(), "rgb")
    material.CreateSurfaceOutput().ConnectToSource(surface.ConnectableAPI(), "surface")
    return material


def build_stage(
    out: Path, points: np.ndarray, faces: np.ndarray, corner_uv: np.ndarray | None = None,
    texture: Path | None = None, name: str = "Asset", up_axis: str = UsdGeom.Tokens.y,
) -> tuple[Path, str]:
    """Write `out` (shot layer) over `out.stem + '.asset.usdc'`; returns (shot path, mesh prim path)."""
    out.parent.mkdir(parents=True, exist_ok=True)
    asset_path = out.with_name(f"{out.stem}.asset.usdc")
    asset = Usd.Stage.CreateInMemory()
    UsdGeom.SetStageUpAxis(asset, up_axis)
    UsdGeom.SetStageMetersPerUnit(asset, UsdGeom.LinearUnits.meters)
    root = UsdGeom.Xform.Define(asset, f"/{name}")
    asset.SetDefaultPrim(root.GetPrim())
    mesh_path = f"/{name}/{MESH_NAME}"
    mesh = define_mesh(asset, mesh_path, points, faces, corner_uv)
    if texture is not None:
        texture_copy = out.with_name(f"{out.stem}.{texture.name}")
        shutil.copyfile(texture, texture_copy)
        material = define_textured_material(asset, f"/{name}/Materials/Surface", f"./{texture_copy.name}")
        UsdShade.MaterialBindingAPI.Apply(mesh.GetPrim()).Bind(material)
    export_layer(asset.GetRootLayer(), asset_path)
    shot = Sdf.Layer.CreateAnonymous(out.name)
    shot.pseudoRoot.SetInfo("upAxis", up_axis)
    shot.pseudoRoot.SetInfo("metersPerUnit", 1.0)
    shot.pseudoRoot.SetInfo("defaultPrim", name)
    shot.subLayerPaths = [os.path.relpath(asset_path, out.parent)]
    export_layer(shot, out)
    return out, mesh_path


def build_spot_stage(out: Path) -> tuple[Path, str]:
    """The bundled Spot, normalised as authored (Y up, metres), with its texture."""
    obj, texture = bundled_spot()
    points, faces, corner_uv = load_obj(obj)
    return build_stage(out, points, faces, corner_uv, texture=texture, name="Spot")


PRIMITIVE_RADIUS = 0.5
SPHERE_SUBDIVISIONS = 3
CUBE_SUBDIVISIONS = 4


def primitive_mesh(kind: str) -> tuple[np.ndarray, np.ndarray]:
    """A closed triangle sphere (icosphere) or cube (subdivided) of radius ~0.5 at the origin."""
    if kind == "sphere":
        mesh = trimesh.creation.icosphere(subdivisions=SPHERE_SUBDIVISIONS, radius=PRIMITIVE_RADIUS)
    elif kind == "cube":
        mesh = trimesh.creation.box(extents=(2 * PRIMITIVE_RADIUS,) * 3)
        for _ in range(CUBE_SUBDIVISIONS):
            mesh = mesh.subdivide()
    else:
        raise InputError(f"--primitive {kind!r}: expected sphere or cube")
    return np.asarray(mesh.vertices, dtype=np.float32), np.asarray(mesh.faces, dtype=np.int64)


def build_primitive_stage(out: Path, kind: str, bounds: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[Path, str]:
    """A shot layer over a primitive asset with every face selected (the text-to-3D setting).

    With `bounds` (a reference's (min, max) corners) the primitive is centred in them and
    scaled to the same bounding radius, so the target starts in view and inside the field."""
    from magicclay.usd.select_cmd import select_faces

    if out.exists():
        raise InputError(f"--output {out}: already exists")
    points, faces = primitive_mesh(kind)
    if bounds is not None:
        low, high = (np.asarray(b, dtype=np.float64) for b in bounds)
        radius = 0.5 * np.linalg.norm(high - low)
        points = (points / PRIMITIVE_RADIUS * radius + 0.5 * (low + high)).astype(np.float32)
    stage_path, prim = build_stage(out, points, faces, name="Generated")
    select_faces(stage_path, prim, faces=np.arange(len(faces)))
    return stage_path, prim
