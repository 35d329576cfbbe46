"""Stages and edits shared by the USD tests."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import torch
from pxr import Gf, Usd, UsdSkel, Vt

from magicclay.mesh import SurfaceMesh
from magicclay.mesh.attributes import blend_rows, concat_rows
from magicclay.usd.assets import build_stage, load_obj
from tests.conftest import shared_data

CESIUM_MAN = ("usd-wg", "CesiumMan", "CesiumMan.usdz")
RIGGED_SIMPLE = ("usd-wg", "RiggedSimple", "RiggedSimple.usdz")
SPLIT_OFFSET = 0.01


def spot_stage(folder: Path) -> tuple[Path, str]:
    points, faces, corner_uv = load_obj(shared_data("spot", "spot_triangulated.obj"))
    return build_stage(folder / "spot.usda", points, faces, corner_uv, texture=shared_data("spot", "spot_texture.png"), name="Spot")


def quad_stage(folder: Path) -> tuple[Path, str]:
    """A 4x4 grid of quads (an open mesh) with a vertex primvar, a uniform primvar and a face subset."""
    from pxr import Sdf, Usd, UsdGeom, Vt

    n = 5
    xs, ys = np.meshgrid(np.arange(n, dtype=np.float32), np.arange(n, dtype=np.float32))
    points = np.stack([xs.ravel(), ys.ravel(), np.zeros(n * n, np.float32)], axis=1)
    quads = np.array([[r * n + c, r * n + c + 1, (r + 1) * n + c + 1, (r + 1) * n + c] for r in range(n - 1) for c in range(n - 1)])
    path, prim = build_stage(folder / "grid.usda", points, quads[:, :3], None, name="Grid")
    asset = Usd.Stage.Open(str(path.with_name("grid.asset.usdc")))
    mesh = UsdGeom.Mesh(asset.GetPrimAtPath(prim))
    mesh.GetFaceVertexCountsAttr().Set(Vt.IntArray([4] * len(quads)))
    mesh.GetFaceVertexIndicesAttr().Set(Vt.IntArray(quads.ravel().tolist()))
    api = UsdGeom.PrimvarsAPI(mesh)
    api.CreatePrimvar("heat", Sdf.ValueTypeNames.FloatArray, UsdGeom.Tokens.vertex).Set(Vt.FloatArray((points[:, 0] * 10 + points[:, 1]).tolist()))
    api.CreatePrimvar("faceId", Sdf.ValueTypeNames.IntArray, UsdGeom.Tokens.uniform).Set(Vt.IntArray(list(range(len(quads)))))
    UsdGeom.Subset.CreateGeomSubset(mesh, "left", UsdGeom.Tokens.face, Vt.IntArray([0, 4, 8, 12]), "parts")
    asset.GetRootLayer().Save()
    return path, prim


def split_selected(mesh: SurfaceMesh, selected_triangles: np.ndarray, offset: float = SPLIT_OFFSET) -> SurfaceMesh:
    """Split each selected triangle 1->3 at its centroid, pushed `offset` along the face normal."""
    faces = mesh.faces
    chosen = torch.from_numpy(np.flatnonzero(selected_triangles))
    parents = faces[chosen]
    weights = torch.full(parents.shape, 1.0 / 3.0)
    new_rows = blend_rows(mesh.vertex_attrs, parents, weights)
    corners = mesh.vertices[parents]
    normal = torch.linalg.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    centre = corners.mean(dim=1) + offset * normal / normal.norm(dim=1, keepdim=True)
    centre_ids = mesh.num_vertices + torch.arange(len(chosen))
    a, b, c = parents.unbind(1)
    children = torch.cat([torch.stack([a, b, centre_ids], 1), torch.stack([b, c, centre_ids], 1), torch.stack([c, a, centre_ids], 1)])
    keep = torch.ones(len(faces), dtype=torch.bool)
    keep[chosen] = False
    face_attrs = {k: torch.cat([v[keep], v[chosen].repeat(3, *[1] * (v.dim() - 1))]) for k, v in mesh.face_attrs.items()}
    return SurfaceMesh(
        vertices=torch.cat([mesh.vertices, centre.to(mesh.vertices.dtype)]),
        faces=torch.cat([faces[keep], children]),
        frozen=torch.cat([mesh.frozen, torch.zeros(len(chosen), dtype=torch.bool)]),
        vertex_attrs=concat_rows(mesh.vertex_attrs, new_rows),
        face_attrs=face_attrs,
    )


def commit_split(stage_path: Path, prim: str, faces, offset: float = SPLIT_OFFSET):
    """(the stage's edit input with only `faces` selected, the edit committed in place that
    splits each of their triangles 1->3, `split_selected`)."""
    from magicclay.usd.commit import commit_edit
    from magicclay.usd.read import read_edit_input

    edit_input = read_edit_input(stage_path, prim, require_selection=False)
    edit_input.selected_faces[:] = False
    edit_input.selected_faces[faces] = True
    edited = split_selected(edit_input.surface_mesh(), edit_input.selected_triangles, offset)
    return edit_input, commit_edit(stage_path, edit_input, edited, {}, "split")


def folder_digest(folder: Path) -> dict[str, str]:
    """Path -> sha256 of every file below `folder` (to prove a failed command changed nothing)."""
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.rglob("*")) if p.is_file()}


BLEND_GRID = 4
BLEND_MOVED_POINTS = np.array([5, 6, 9, 10, 15])
BLEND_SELECTED_FACES = [8, 9, 10, 11, 0]


def _grid_under_skel_root(folder: Path, name: str) -> tuple[Path, str, Usd.Stage]:
    """A triangulated BLEND_GRID² grid whose root prim is a SkelRoot: (shot path, mesh path, asset stage)."""
    xs, ys = np.meshgrid(np.arange(BLEND_GRID, dtype=np.float32), np.arange(BLEND_GRID, dtype=np.float32))
    points = np.stack([xs.ravel(), ys.ravel(), np.zeros(BLEND_GRID**2, np.float32)], axis=1)
    corner = (np.arange(BLEND_GRID - 1)[:, None] * BLEND_GRID + np.arange(BLEND_GRID - 1)[None]).ravel()
    quads = np.stack([corner, corner + 1, corner + BLEND_GRID + 1, corner + BLEND_GRID], axis=1)
    triangles = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
    path, prim = build_stage(folder / f"{name.lower()}.usda", points, triangles, name=name)
    asset = Usd.Stage.Open(str(path.with_name(f"{name.lower()}.asset.usdc")))
    asset.GetPrimAtPath(f"/{name}").SetTypeName("SkelRoot")
    return path, prim, asset


def rigid_stage(folder):
    """A grid rigidly bound to a one-joint skeleton: constant skel:jointIndices / jointWeights
    (element size 1), the usual binding of props."""
    path, prim, asset = _grid_under_skel_root(folder, "Prop")
    skeleton = UsdSkel.Skeleton.Define(asset, "/Prop/Skel")
    skeleton.CreateJointsAttr(["root"])
    skeleton.CreateBindTransformsAttr(Vt.Matrix4dArray([Gf.Matrix4d(1.0)]))
    skeleton.CreateRestTransformsAttr(Vt.Matrix4dArray([Gf.Matrix4d(1.0)]))
    binding = UsdSkel.BindingAPI.Apply(asset.GetPrimAtPath(prim))
    binding.CreateSkeletonRel().AddTarget(skeleton.GetPath())
    binding.CreateJointIndicesPrimvar(constant=True, elementSize=1).Set(Vt.IntArray([0]))
    binding.CreateJointWeightsPrimvar(constant=True, elementSize=1).Set(Vt.FloatArray([1.0]))
    asset.GetRootLayer().Save()
    return path, prim


def indexed_skin_stage(folder):
    """A grid bound to a two-joint skeleton by indexed vertex jointIndices / jointWeights (one
    influence): the points of its left half on joint 0, the others on joint 1, each value stored once."""
    path, prim, asset = _grid_under_skel_root(folder, "Limb")
    skeleton = UsdSkel.Skeleton.Define(asset, "/Limb/Skel")
    skeleton.CreateJointsAttr(["root", "root/tip"])
    skeleton.CreateBindTransformsAttr(Vt.Matrix4dArray([Gf.Matrix4d(1.0)] * 2))
    skeleton.CreateRestTransformsAttr(Vt.Matrix4dArray([Gf.Matrix4d(1.0)] * 2))
    binding = UsdSkel.BindingAPI.Apply(asset.GetPrimAtPath(prim))
    binding.CreateSkeletonRel().AddTarget(skeleton.GetPath())
    side = (np.arange(BLEND_GRID**2) % BLEND_GRID >= BLEND_GRID // 2).astype(int).tolist()
    joints = binding.CreateJointIndicesPrimvar(constant=False, elementSize=1)
    joints.Set(Vt.IntArray([0, 1]))
    joints.SetIndices(Vt.IntArray(side))
    weights = binding.CreateJointWeightsPrimvar(constant=False, elementSize=1)
    weights.Set(Vt.FloatArray([1.0]))
    weights.SetIndices(Vt.IntArray([0] * BLEND_GRID**2))
    asset.GetRootLayer().Save()
    return path, prim


def blend_shape_stage(folder):
    """A triangulated grid under a SkelRoot with one sparse BlendShape child of the mesh."""
    path, prim, asset = _grid_under_skel_root(folder, "Face")
    shape = UsdSkel.BlendShape.Define(asset, f"{prim}/Smile")
    offsets = np.random.default_rng(0).normal(size=(len(BLEND_MOVED_POINTS), 3)).astype(np.float32)
    shape.CreateOffsetsAttr(Vt.Vec3fArray.FromNumpy(offsets))
    shape.CreatePointIndicesAttr(Vt.IntArray(BLEND_MOVED_POINTS.tolist()))
    binding = UsdSkel.BindingAPI.Apply(asset.GetPrimAtPath(prim))
    binding.CreateBlendShapesAttr(["smile"])
    binding.CreateBlendShapeTargetsRel().AddTarget(shape.GetPath())
    asset.GetRootLayer().Save()
    return path, prim, str(shape.GetPath())


CAGE_RADIUS = 0.5


def quad_sphere(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(points (P, 3) float32, quads (6n², 4), corner uvs (6n², 4, 2)) of a cube whose faces are
    n × n quads, pushed onto a sphere of CAGE_RADIUS: an all-quad Catmull–Clark cage with eight
    valence-3 points. Each cube face is a uv chart of a 3 × 2 atlas."""
    grid = np.linspace(-1.0, 1.0, n + 1)
    keys, quads, uvs = {}, [], []
    frames = [(0, 1, 2, 1.0), (0, 1, 2, -1.0), (1, 2, 0, 1.0), (1, 2, 0, -1.0), (2, 0, 1, 1.0), (2, 0, 1, -1.0)]
    for side, (a, b, c, sign) in enumerate(frames):
        ids = np.empty((n + 1, n + 1), dtype=np.int64)
        for i, u in enumerate(grid):
            for j, v in enumerate(grid):
                point = np.zeros(3)
                point[a], point[b], point[c] = u * sign, v, sign
                ids[i, j] = keys.setdefault(tuple(np.round(point, 9)), len(keys))
        for i in range(n):
            for j in range(n):
                quads.append([ids[i, j], ids[i + 1, j], ids[i + 1, j + 1], ids[i, j + 1]])
                corner = np.array([[i, j], [i + 1, j], [i + 1, j + 1], [i, j + 1]], dtype=np.float64) / n
                uvs.append((corner + [side % 3, side // 3]) / [3.0, 2.0])
    points = np.array(list(keys), dtype=np.float64)
    points = CAGE_RADIUS * points / np.linalg.norm(points, axis=1, keepdims=True)
    quads = np.asarray(quads)
    corners = points[quads]
    normal = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    if (np.einsum("ij,ij->i", normal, corners.mean(axis=1)) < 0).any():  # wind every quad outward
        quads, uvs = quads[:, ::-1], [uv[::-1] for uv in uvs]
    return points.astype(np.float32), quads, np.asarray(uvs, dtype=np.float32)


def cage_stage(folder: Path, n: int = 4, name: str = "Cage", texture: Path | None = None,
               points: np.ndarray | None = None) -> tuple[Path, str]:
    """A shot over a quad-sphere Catmull–Clark cage (`quad_sphere`) with a faceVarying st; its
    `points` replaced when given (a sculpted target of the same cage)."""
    from pxr import Sdf, UsdGeom

    cage_points, quads, uvs = quad_sphere(n)
    path, prim = build_stage(folder / f"{name.lower()}.usda", cage_points if points is None else points,
                             quads[:, :3], uvs[:, :3], texture=texture, name=name)
    asset = Usd.Stage.Open(str(path.with_name(f"{name.lower()}.asset.usdc")))
    mesh = UsdGeom.Mesh(asset.GetPrimAtPath(prim))
    mesh.GetFaceVertexCountsAttr().Set(Vt.IntArray([4] * len(quads)))
    mesh.GetFaceVertexIndicesAttr().Set(Vt.IntArray(quads.ravel().tolist()))
    mesh.GetSubdivisionSchemeAttr().Set(UsdGeom.Tokens.catmullClark)
    values, indices = np.unique(uvs.reshape(-1, 2), axis=0, return_inverse=True)
    st = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray, UsdGeom.Tokens.faceVarying)
    st.Set(Vt.Vec2fArray.FromNumpy(np.ascontiguousarray(values)))
    st.SetIndices(Vt.IntArray(indices.ravel().tolist()))
    asset.GetRootLayer().Save()
    return path, prim

