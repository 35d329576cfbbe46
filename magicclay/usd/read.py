"""`read_edit_input`: everything the optimizer and the layer writer need from a stage, read once."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from functools import cached_property
from pathlib import Path

import numpy as np
import torch
from pxr import Gf, Usd, UsdGeom, UsdShade, UsdSkel

from magicclay.errors import InputError
from magicclay.mesh import SurfaceMesh
from magicclay.mesh.subdivision import (
    BILINEAR,
    NONE,
    Refinement,
    SubdivisionCage,
    SubdivisionRules,
    polygon_edges,
    refine,
    refine_face_varying,
)
from magicclay.mesh.weld import weld
from magicclay.usd.primvars import STATIC_TIME, MeshSizes, PrimvarData, read_primvars
from magicclay.usd.selection import read_selection
from magicclay.usd.skin import SkinBinding, read_skin
from magicclay.usd.stage import find_mesh, open_stage
from magicclay.usd.subdivision import read_subdivision

# Vertex attribute columns of the welded SurfaceMesh (see SurfaceMesh's transfer rules).
SOURCE_INDEX = "source_index"
SOURCE_TRIANGLE = "source_triangle"
SKIN_WEIGHTS = "skin_weights"
PRIMVAR_PREFIX = "primvar:"
BLENDSHAPE_PREFIX = "blendshape:"
INBETWEEN_SEPARATOR = "#"
# Target shapes `read_reference_mesh` reads with trimesh rather than USD.
MESH_SUFFIXES = (".obj", ".ply", ".stl", ".off", ".glb", ".gltf")
# Refinement of a subdivision surface's cage (EditConfig.subdivision's defaults).
DEFAULT_LEVELS = 2


@dataclass
class SubsetData:
    name: str
    element_type: str
    family: str
    indices: np.ndarray


@dataclass
class BlendShapeData:
    """A BlendShape's offsets, dense (N, 3) over the mesh's points (zero where it does not move
    a point), and its inbetweens' (name -> dense (N, 3)), which share its pointIndices."""

    path: str
    offsets: np.ndarray
    inbetweens: dict[str, np.ndarray] = field(default_factory=dict)

    def column(self, inbetween: str | None = None) -> str:
        """The attribute column of the shape's offsets, or of its inbetween `inbetween`'s."""
        return BLENDSHAPE_PREFIX + self.path + ("" if inbetween is None else INBETWEEN_SEPARATOR + inbetween)

    def columns(self) -> dict[str, np.ndarray]:
        """Attribute column name -> dense offsets, the shape's and each inbetween's."""
        return {self.column(): self.offsets, **{self.column(name): offsets for name, offsets in self.inbetweens.items()}}


@dataclass
class Surface:
    """The surface a renderer shows: the polygons' triangles, or a subdivision surface's cage
    refined to its limit surface. points (P, 3) float32 local; triangles (T, 3) int64 into them,
    wound outward; tri_face (T,) the polygon each lies in; refinement: the cage's stencil and
    refined quads (two triangles each, in order), None for `subdivisionScheme = none`."""

    points: np.ndarray
    triangles: np.ndarray
    tri_face: np.ndarray
    refinement: Refinement | None = None


@dataclass
class EditInput:
    """The mesh prim to edit, as arrays exactly as authored plus a welded triangle mesh.

    points (N, 3) float32 in the mesh's local space; counts (P,), indices (C,) as authored.
    triangles (T, 3) index points; tri_face (T,) is each triangle's polygon; tri_corner (T, 3)
    each corner's position in the face-vertex list (for faceVarying data). The triangles wind
    right-handed (counter-clockwise seen from outside) whatever the mesh's `orientation`:
    `left_handed` says the authored polygons wind the other way.
    point_to_welded (N,) maps points to welded vertices (W), first occurrence first.
    texture: the bound diffuse texture (`magicclay.usd.shading.FrozenTexture`) when it was
    read (`magicclay.usd.shading.read_textured_input`) and the input has one.
    subdivision: its subdivision rules; a subdivision surface (scheme other than none) is not
    welded (its cage's points are its vertices) and is optimised and judged on its cage refined
    `levels` times (`surface`, at the limit when `limit`).
    """

    stage_path: Path
    prim_path: str
    up_axis: str
    meters_per_unit: float
    points: np.ndarray
    counts: np.ndarray
    indices: np.ndarray
    triangles: np.ndarray
    tri_face: np.ndarray
    tri_corner: np.ndarray
    point_to_welded: np.ndarray
    welded_points: np.ndarray
    selected_faces: np.ndarray
    primvars: dict[str, PrimvarData]
    normals: np.ndarray | None
    normals_interpolation: str | None
    skin: SkinBinding | None
    blend_shapes: list[BlendShapeData]
    subsets: list[SubsetData]
    material_binding: str | None
    local_to_world: Gf.Matrix4d
    extra: dict = field(default_factory=dict)
    texture: object | None = None
    left_handed: bool = False
    subdivision: SubdivisionRules = field(default_factory=lambda: SubdivisionRules(scheme=NONE))
    levels: int = DEFAULT_LEVELS
    limit: bool = True

    @property
    def subdivided(self) -> bool:
        return self.subdivision.subdivided

    @cached_property
    def surface(self) -> Surface:
        """The surface every figure and render of the edit looks at (see `Surface`)."""
        if not self.subdivided:
            return Surface(self.points, self.triangles, self.tri_face)
        refinement = refine(self.counts, self.indices, len(self.points), self.subdivision, self.levels, self.limit)
        points = (refinement.stencil @ self.points.astype(np.float64)).astype(np.float32)
        triangles = refinement.triangles
        if self.left_handed:
            triangles = triangles[:, OTHER_WINDING]
        return Surface(points, triangles, refinement.triangle_face, refinement)

    @property
    def selected_surface_triangles(self) -> np.ndarray:
        return self.selected_faces[self.surface.tri_face]

    def surface_corner_values(self, primvar: PrimvarData) -> np.ndarray:
        """(T, 3, K) a vertex, varying or faceVarying primvar's values at the corners of the surface's
        triangles: the authored values, or on a subdivision surface the values refined as
        renderers refine them (vertex data by the subdivision rules, varying data bilinearly,
        faceVarying data by `faceVaryingLinearInterpolation` on the topology of equal values at
        each point, as Blender reads it)."""
        values = flattened(primvar).reshape(-1, primvar.element_size * int(np.prod(primvar.values.shape[1:])))
        per_corner = values if primvar.interpolation == UsdGeom.Tokens.faceVarying else values[self.indices]
        if not self.subdivided:
            return per_corner[self.tri_corner]
        surface = self.surface
        if primvar.interpolation == UsdGeom.Tokens.vertex:
            return (surface.refinement.stencil @ values.astype(np.float64))[surface.triangles].astype(values.dtype)
        if primvar.interpolation == UsdGeom.Tokens.varying:
            bilinear = refine(self.counts, self.indices, len(self.points), SubdivisionRules(scheme=BILINEAR), self.levels)
            return (bilinear.stencil @ values.astype(np.float64))[surface.triangles].astype(values.dtype)
        distinct, ids = np.unique(per_corner, axis=0, return_inverse=True)
        refined = refine_face_varying(self.counts, self.indices, len(self.points), ids.ravel(), len(distinct), self.subdivision,
                                      self.levels, self.limit)
        triangles = refined.triangles[:, OTHER_WINDING] if self.left_handed else refined.triangles
        return (refined.stencil @ distinct.astype(np.float64))[triangles].astype(values.dtype)

    def subdivision_cage(self, device: str | torch.device = "cpu") -> SubdivisionCage | None:
        """The cage of a subdivision surface as the edit moves it (None for scheme none): its
        points with the frozen mask, polygons and edges, and the stencil of `surface_mesh`'s vertices."""
        if not self.subdivided:
            return None
        cage = SurfaceMesh(
            vertices=torch.from_numpy(self.points.copy()),
            faces=torch.from_numpy(self.triangles.copy()),
            frozen=torch.from_numpy(self.frozen_welded()),
            vertex_attrs={SOURCE_INDEX: torch.arange(len(self.points), dtype=torch.long)},
            face_attrs={SOURCE_TRIANGLE: torch.arange(len(self.triangles), dtype=torch.long)},
        )
        return SubdivisionCage(mesh_to_device(cage, device), self.counts, self.indices, polygon_edges(self.counts, self.indices),
                               self.surface.refinement.stencil)

    @property
    def sizes(self) -> MeshSizes:
        return MeshSizes(points=len(self.points), faces=len(self.counts), face_vertices=len(self.indices))

    @property
    def selected_triangles(self) -> np.ndarray:
        return self.selected_faces[self.tri_face]

    def frozen_welded(self) -> np.ndarray:
        """(W,) bool: welded vertices touching an unselected face never move."""
        frozen = np.zeros(len(self.welded_points), dtype=bool)
        frozen[self.point_to_welded[self.triangles[~self.selected_triangles]].ravel()] = True
        return frozen

    @property
    def local_up_axis(self) -> str:
        """The axis of the mesh's local space ("Y", "Z", or "-Y", "-Z" for a prim turned upside
        down) that its transform turns up in the world, where the cameras stand: a Z-up asset
        turned into a Y-up shot is Z up in its own points. The stage's `up_axis` where the
        transform turns an X axis onto it."""
        world_up = Gf.Vec3d(0.0, 1.0, 0.0) if self.up_axis == "Y" else Gf.Vec3d(0.0, 0.0, 1.0)
        local = np.asarray(self.local_to_world.GetInverse().TransformDir(world_up))
        axis = int(np.argmax(np.abs(local)))
        if axis == 0:
            return self.up_axis
        return ("" if local[axis] > 0 else "-") + {1: "Y", 2: "Z"}[axis]

    def surface_mesh(self, device: str | torch.device = "cpu") -> SurfaceMesh:
        """The welded triangle mesh with every per-vertex quantity in its attribute table; for a
        subdivision surface its limit surface (`surface`), whose vertices are no cage points and
        carry no attributes (the cage does). Its frozen mask is the selection's, as for any mesh
        (vertices of the kept polygons' surface); which of its vertices move is the cage's
        business (`SubdivisionCage.moving`: the kept surface next to the selection moves too)."""
        if self.subdivided:
            return self._limit_mesh(device)
        first_point = first_points(self.point_to_welded, len(self.welded_points))
        vertex_attrs = {SOURCE_INDEX: torch.arange(len(self.welded_points), dtype=torch.long)}
        for name, primvar in self.primvars.items():
            if primvar.interpolation in (UsdGeom.Tokens.vertex, UsdGeom.Tokens.varying) and primvar.is_transferable and not name.startswith("skel:"):
                per_point = flattened(primvar).reshape(len(self.points), -1)
                vertex_attrs[PRIMVAR_PREFIX + name] = torch.from_numpy(per_point[first_point].astype(np.float32))
        if self.skin is not None:
            vertex_attrs[SKIN_WEIGHTS] = torch.from_numpy(self.skin.dense[first_point])
        for shape in self.blend_shapes:
            for name, offsets in shape.columns().items():
                vertex_attrs[name] = torch.from_numpy(offsets[first_point].astype(np.float32))
        mesh = SurfaceMesh(
            vertices=torch.from_numpy(self.welded_points.copy()),
            faces=torch.from_numpy(self.point_to_welded[self.triangles]),
            frozen=torch.from_numpy(self.frozen_welded()),
            vertex_attrs=vertex_attrs,
            face_attrs={SOURCE_TRIANGLE: torch.arange(len(self.triangles), dtype=torch.long)},
        )
        return mesh_to_device(mesh, device)


    def _limit_mesh(self, device) -> SurfaceMesh:
        surface = self.surface
        frozen = np.zeros(len(surface.points), dtype=bool)
        frozen[surface.triangles[~self.selected_surface_triangles].ravel()] = True
        mesh = SurfaceMesh(
            vertices=torch.from_numpy(surface.points.copy()),
            faces=torch.from_numpy(surface.triangles.copy()),
            frozen=torch.from_numpy(frozen),
            vertex_attrs={SOURCE_INDEX: torch.arange(len(surface.points), dtype=torch.long)},
            face_attrs={SOURCE_TRIANGLE: torch.arange(len(surface.triangles), dtype=torch.long)},
        )
        return mesh_to_device(mesh, device)


def mesh_to_device(mesh: SurfaceMesh, device) -> SurfaceMesh:
    """A copy of `mesh` with every tensor on `device`."""
    return SurfaceMesh(
        vertices=mesh.vertices.to(device),
        faces=mesh.faces.to(device),
        frozen=mesh.frozen.to(device),
        vertex_attrs={k: v.to(device) for k, v in mesh.vertex_attrs.items()},
        face_attrs={k: v.to(device) for k, v in mesh.face_attrs.items()},
    )


def first_points(point_to_welded: np.ndarray, num_welded: int) -> np.ndarray:
    """(W,) the lowest original point index of each welded vertex."""
    first = np.full(num_welded, len(point_to_welded), dtype=np.int64)
    np.minimum.at(first, point_to_welded, np.arange(len(point_to_welded)))
    return first


def flattened(primvar: PrimvarData) -> np.ndarray:
    """Values per addressed element (indices resolved), elementSize rows per element."""
    if primvar.indices is None:
        return primvar.values
    size = primvar.element_size
    grouped = primvar.values[: primvar.num_value_elements() * size].reshape(-1, size, *primvar.values.shape[1:])
    return grouped[primvar.indices].reshape(-1, *primvar.values.shape[1:])


# A triangle's corners in the other winding, its first corner first.
OTHER_WINDING = [0, 2, 1]


def triangulate(counts: np.ndarray, indices: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fan-triangulate polygons: (triangles (T,3) point ids, tri_face (T,), tri_corner (T,3) face-vertex ids)."""
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    fan = np.maximum(counts - 2, 0)
    tri_face = np.repeat(np.arange(counts.size), fan)
    offset_in_face = np.arange(tri_face.size) - np.repeat(np.cumsum(fan) - fan, fan)
    base = starts[tri_face]
    tri_corner = np.stack([base, base + offset_in_face + 1, base + offset_in_face + 2], axis=1)
    return indices[tri_corner], tri_face, tri_corner


def read_edit_input(stage_or_path, prim_path: str | None = None, selection: str | None = None, require_selection: bool = True,
                    levels: int = DEFAULT_LEVELS, limit: bool = True, prim_option: str = "--prim") -> EditInput:
    """Read the mesh to edit from a stage (path or opened Usd.Stage), without its texture
    (`magicclay.usd.shading.read_textured_input` reads that too: an edit needs it, a selection
    does not). A subdivision surface is refined `levels` times (at its limit when `limit`) wherever its
    surface is looked at (`EditInput.surface`). Errors about which mesh name `prim_option`."""
    stage = stage_or_path if isinstance(stage_or_path, Usd.Stage) else open_stage(stage_or_path)
    mesh = find_mesh(stage, prim_path, prim_option)
    where = str(mesh.GetPath())
    points = np.asarray(mesh.GetPointsAttr().Get(STATIC_TIME) or [], dtype=np.float32)
    counts = np.asarray(mesh.GetFaceVertexCountsAttr().Get(STATIC_TIME) or [], dtype=np.int64)
    indices = np.asarray(mesh.GetFaceVertexIndicesAttr().Get(STATIC_TIME) or [], dtype=np.int64)
    _check_topology(where, points, counts, indices)
    triangles, tri_face, tri_corner = triangulate(counts, indices)
    left_handed = mesh.GetOrientationAttr().Get() == UsdGeom.Tokens.leftHanded
    if left_handed:
        tri_corner = tri_corner[:, OTHER_WINDING]
        triangles = indices[tri_corner]
    subdivision = read_subdivision(mesh, counts, indices, len(points))
    if subdivision.subdivided:  # the cage's points are the surface's vertices, coincident or not
        welded_points, point_to_welded = points, torch.arange(len(points))
    else:
        welded_points, _, point_to_welded = weld(torch.from_numpy(points.copy()), torch.from_numpy(triangles))
        welded_points = welded_points.numpy()
    selected = (
        read_selection(mesh, selection, counts, indices, len(points))
        if require_selection or selection
        else np.ones(counts.size, dtype=bool)
    )
    normals_attr = mesh.GetNormalsAttr()
    normals = normals_attr.Get(STATIC_TIME)
    edit_input = EditInput(
        stage_path=Path(stage.GetRootLayer().realPath or stage.GetRootLayer().identifier),
        prim_path=where,
        up_axis=str(UsdGeom.GetStageUpAxis(stage)),
        meters_per_unit=float(UsdGeom.GetStageMetersPerUnit(stage)),
        points=points,
        counts=counts,
        indices=indices,
        triangles=triangles,
        tri_face=tri_face,
        tri_corner=tri_corner,
        point_to_welded=point_to_welded.numpy(),
        welded_points=welded_points,
        selected_faces=selected,
        primvars=read_primvars(mesh),
        normals=np.asarray(normals, dtype=np.float32) if normals is not None else None,
        normals_interpolation=str(mesh.GetNormalsInterpolation()) if normals is not None else None,
        skin=read_skin(mesh, len(points)),
        blend_shapes=_read_blend_shapes(mesh, len(points)),
        subsets=_read_subsets(mesh),
        material_binding=_material_binding(mesh),
        local_to_world=UsdGeom.Xformable(mesh).ComputeLocalToWorldTransform(STATIC_TIME),
        left_handed=left_handed,
        subdivision=subdivision,
        levels=levels,
        limit=limit,
    )
    return edit_input


@dataclass
class ReferenceMesh:
    """A target shape as read, once: a mesh file's triangles (taken to be in the edited prim's
    local space already), or a stage's mesh prim, placed per edited input by `placed`."""

    path: Path
    file_mesh: tuple[np.ndarray, np.ndarray] | None = None
    prim_input: EditInput | None = None

    def placed(self, edit_input: EditInput | None) -> tuple[np.ndarray, np.ndarray]:
        """Target triangles in `edit_input`'s prim-local space (the reference's world when None);
        a subdivision surface's limit surface, refined as the edited input is.
        (vertices (N, 3) float32, faces (M, 3) int64)."""
        if self.file_mesh is not None:
            return self.file_mesh
        target = self.prim_input
        to_local = target.local_to_world
        if edit_input is not None:
            target = replace(target, levels=edit_input.levels, limit=edit_input.limit)
            to_local = to_local * world_to_world(target, edit_input) * edit_input.local_to_world.GetInverse()
        # A subdivision surface's target is the surface it renders as.
        points, triangles = ((target.surface.points, target.surface.triangles) if target.subdivided
                             else (target.welded_points, target.point_to_welded[target.triangles]))
        homogeneous = np.concatenate([points.astype(np.float64), np.ones((len(points), 1))], axis=1)
        placed = homogeneous @ np.asarray(to_local)
        return placed[:, :3].astype(np.float32), triangles


def read_reference_mesh(path: Path, prim: str | None = None) -> ReferenceMesh:
    """A target shape: a USD stage (its one mesh, or the mesh `prim`) or a mesh file."""
    if path.suffix.lower() in MESH_SUFFIXES:
        import trimesh

        try:
            mesh = trimesh.load(str(path), force="mesh", process=True)
        except (ValueError, OSError) as exc:
            raise InputError(f"--reference {path}: cannot read mesh ({exc})") from None
        return ReferenceMesh(path, file_mesh=(np.asarray(mesh.vertices, dtype=np.float32), np.asarray(mesh.faces, dtype=np.int64)))
    return ReferenceMesh(path, prim_input=read_edit_input(path, prim, require_selection=False, prim_option="--reference-prim"))


# Row vectors: a Z-up world turned a quarter about X has its up along +Y, and back.
UP_AXIS_TURN_DEG = {("Z", "Y"): -90.0, ("Y", "Z"): 90.0}


def world_to_world(source: EditInput, destination: EditInput) -> Gf.Matrix4d:
    """The matrix taking `source`'s stage world into `destination`'s: its units scaled to
    theirs (metersPerUnit), its up axis turned onto theirs."""
    matrix = Gf.Matrix4d(1.0).SetScale(source.meters_per_unit / destination.meters_per_unit)
    turn = UP_AXIS_TURN_DEG.get((source.up_axis, destination.up_axis))
    if turn is not None:
        matrix = Gf.Matrix4d(1.0).SetRotate(Gf.Rotation(Gf.Vec3d(1.0, 0.0, 0.0), turn)) * matrix
    return matrix


def check_not_animated(stage: Usd.Stage, prim_path: str) -> None:
    """Fail when an attribute the edit rewrites (points, topology, normals, primvars) holds more
    than one time sample: the edit authors one value in a stronger layer, which would hide the
    animation."""
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath(prim_path))
    attributes = [mesh.GetPointsAttr(), mesh.GetFaceVertexCountsAttr(), mesh.GetFaceVertexIndicesAttr(), mesh.GetNormalsAttr()]
    for primvar in UsdGeom.PrimvarsAPI(mesh).GetAuthoredPrimvars():
        attributes += [primvar.GetAttr(), primvar.GetIndicesAttr()]
    for attribute in attributes:
        samples = attribute.GetNumTimeSamples() if attribute else 0
        if samples > 1:  # exporters write a static mesh as a single sample
            raise InputError(f"{attribute.GetPath()} has {samples} time samples (an animation or point cache): the edit writes one "
                             "value, which would hide them; edit the rest pose without the cache, and drive the result by "
                             "skinning or re-apply the cache after")


def _check_topology(where: str, points: np.ndarray, counts: np.ndarray, indices: np.ndarray) -> None:
    if points.size == 0 or counts.size == 0:
        raise InputError(f"{where}: mesh has no points or no faces")
    if not np.isfinite(points).all():
        bad = int(np.flatnonzero(~np.isfinite(points).all(axis=1))[0])
        raise InputError(f"{where}: point {bad} is not finite (NaN or inf)")
    if counts.min() < 3:
        raise InputError(f"{where}: face {int(np.argmin(counts))} has {int(counts.min())} vertices")
    if counts.sum() != indices.size:
        raise InputError(f"{where}: faceVertexCounts sum to {int(counts.sum())} but there are {indices.size} faceVertexIndices")
    if indices.min() < 0 or indices.max() >= len(points):
        raise InputError(f"{where}: faceVertexIndices reach {int(indices.max())} but there are {len(points)} points")


def _read_subsets(mesh: UsdGeom.Mesh) -> list[SubsetData]:
    return [
        SubsetData(
            name=s.GetPrim().GetName(),
            element_type=str(s.GetElementTypeAttr().Get()),
            family=str(s.GetFamilyNameAttr().Get() or ""),
            indices=np.asarray(s.GetIndicesAttr().Get(STATIC_TIME) or [], dtype=np.int64),
        )
        for s in UsdGeom.Subset.GetAllGeomSubsets(mesh)
    ]


def _read_blend_shapes(mesh: UsdGeom.Mesh, num_points: int) -> list[BlendShapeData]:
    binding = UsdSkel.BindingAPI(mesh.GetPrim())
    targets = binding.GetBlendShapeTargetsRel().GetTargets() if binding.GetBlendShapeTargetsRel() else []
    shapes = []
    for target in targets:
        shape = UsdSkel.BlendShape(mesh.GetPrim().GetStage().GetPrimAtPath(target))
        if not shape:
            raise InputError(f"{mesh.GetPath()}: skel:blendShapeTargets points at {target}, which is not a BlendShape")
        offsets = np.asarray(shape.GetOffsetsAttr().Get(STATIC_TIME) or [], dtype=np.float32).reshape(-1, 3)
        point_indices = shape.GetPointIndicesAttr().Get(STATIC_TIME)
        rows = np.asarray(point_indices, dtype=np.int64) if point_indices else np.arange(len(offsets))
        if rows.size and rows.max() >= num_points:
            raise InputError(f"{target}: pointIndices reach past the mesh's {num_points} points")
        inbetweens = {inbetween.GetAttr().GetBaseName(): _dense_offsets(str(inbetween.GetAttr().GetPath()),
                                                                         inbetween.GetAttr().Get(STATIC_TIME), rows, num_points)
                      for inbetween in shape.GetInbetweens() if inbetween.GetAttr().HasValue()}
        shapes.append(BlendShapeData(str(target), _dense_offsets(str(target), offsets, rows, num_points), inbetweens))
    return shapes


def _dense_offsets(where: str, offsets, rows: np.ndarray, num_points: int) -> np.ndarray:
    """(num_points, 3) of sparse `offsets` over the points `rows`."""
    offsets = np.asarray(offsets if offsets is not None else [], dtype=np.float32).reshape(-1, 3)
    if len(rows) != len(offsets):
        raise InputError(f"{where}: {len(offsets)} offsets for {len(rows)} points (pointIndices)")
    dense = np.zeros((num_points, 3), dtype=np.float32)
    dense[rows] = offsets
    return dense


def _material_binding(mesh: UsdGeom.Mesh) -> str | None:
    material, _ = UsdShade.MaterialBindingAPI(mesh.GetPrim()).ComputeBoundMaterial()
    return str(material.GetPath()) if material else None
