"""The layer writer: one `over` on the edited prim that leaves no primvar stale.

Rules (docs/usd.md): vertex/varying primvars keep their values on surviving input points and
take the mesh's interpolated attribute columns on new points; faceVarying data is kept on
unselected polygons and interpolated from the parent triangle on new ones (with a `bake`,
the texcoords it owns take its baked UDIM charts instead, see bake.py); uniform data is
inherited from the parent polygon; constant data is left alone; normals are recomputed where
the surface changed; skin weights are re-sparsified to the input's influence count; anything
we cannot move is blocked, with a warning.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch
from pxr import Sdf, Usd, UsdGeom, UsdSkel, Vt

from magicclay.mesh import SurfaceMesh
from magicclay.mesh.attributes import resparsify_weights
from magicclay.mesh.subdivision import edge_ids, polygon_edges
from magicclay.mesh.tangents import corner_tangents, point_tangents
from magicclay.usd.bake import BakeResult
from magicclay.usd.primvars import PrimvarData, vt_array, vt_int_array
from magicclay.usd.read import OTHER_WINDING, PRIMVAR_PREFIX, SKIN_WEIGHTS, EditInput, flattened, triangulate
from magicclay.usd.skin import JOINT_INDICES, JOINT_WEIGHTS
from magicclay.usd.transfer import OutputLayout, face_normals, layout_output, parent_barycentrics, vertex_normals

NORMALS = "normals"
# Tangent frames (docs/usd.md): `tangents` float3, or float4 with the bitangent sign in w (glTF's
# layout), and `bitangents` float3, per point or per corner, on the texture's uv set.
TANGENTS, BITANGENTS = "tangents", "bitangents"
TANGENT_UV_SET = "st"
POINT_INTERPOLATIONS = (UsdGeom.Tokens.vertex, UsdGeom.Tokens.varying)
# A new point of a rigidly bound mesh blends dense weight rows that are all the same: its row
# matches theirs up to float32 rounding of the blend.
RIGID_WEIGHT_TOLERANCE = 1e-6


@dataclass
class WriteSummary:
    """What the writer did, for the JSON report."""

    points: int
    faces: int
    new_points: int
    kept_faces: int
    new_faces: int
    transferred: list[str] = field(default_factory=list)
    blocked: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    # A subdivision surface's creases (point pairs) on edges the edit removed: dropped, since a
    # crease needs its edge.
    creases_dropped: list[list[int]] = field(default_factory=list)
    bake: BakeResult | None = field(default=None, repr=False)


def author_edit(
    stage: Usd.Stage, edit_input: EditInput, mesh: SurfaceMesh, layout: OutputLayout | None = None, bake: BakeResult | None = None
) -> WriteSummary:
    """Author `mesh` over `edit_input.prim_path` into the stage's current edit target.

    `layout`: `layout_output(edit_input, mesh)`, computed here when None. With `bake` (a
    `magicclay.usd.bake.plan_bake` on that same layout), the primvars it owns are authored from it
    instead of transferred, with its material opinions; it is left in `summary.bake` for the
    caller to write its textures.
    """
    if layout is None:
        layout = layout_output(edit_input, mesh)
    prim = stage.GetPrimAtPath(edit_input.prim_path)
    usd_mesh = UsdGeom.Mesh(prim)
    usd_mesh.GetPointsAttr().Set(Vt.Vec3fArray.FromNumpy(layout.points))
    usd_mesh.GetFaceVertexCountsAttr().Set(vt_int_array(layout.counts))
    usd_mesh.GetFaceVertexIndicesAttr().Set(vt_int_array(layout.indices))
    usd_mesh.GetExtentAttr().Set(UsdGeom.PointBased.ComputeExtent(Vt.Vec3fArray.FromNumpy(layout.points)))
    summary = WriteSummary(
        points=len(layout.points),
        faces=len(layout.counts),
        new_points=layout.num_new_points,
        kept_faces=len(layout.kept_faces),
        new_faces=len(layout.new_triangles),
    )
    context = _TransferContext(edit_input, mesh, layout)
    corner_normals = _author_normals(usd_mesh, context, summary)
    baked = set(bake.primvars) if bake is not None else set()
    api = UsdGeom.PrimvarsAPI(prim)
    frames = _tangent_frames(context, bake, corner_normals, summary)
    for name, primvar in edit_input.primvars.items():
        if name in (JOINT_INDICES, JOINT_WEIGHTS, NORMALS, *baked) or primvar.interpolation == UsdGeom.Tokens.constant:
            continue
        if frames is not None and _is_tangent_frame(primvar):
            _set_primvar(api.GetPrimvar(name), _rebuilt_frame(primvar, context, *frames))
            summary.transferred.append(f"{name} (rebuilt, MikkTSpace)")
            continue
        target = api.GetPrimvar(name)
        if not primvar.is_transferable:
            _block(target, summary, f"primvars:{name} ({primvar.type_name}) cannot be transferred; blocked")
            continue
        moved = context.transfer(primvar)
        _set_primvar(target, moved)
        summary.transferred.append(name)
    if edit_input.skin is not None:
        _author_skin(prim, context)
        summary.transferred.append("skel:jointIndices/jointWeights")
    _author_blend_shapes(stage, context, summary)
    _author_subsets(stage, context)
    summary.creases_dropped = _dropped_creases(edit_input, layout)
    if bake is not None:
        bake.author(stage, edit_input.prim_path)
        summary.transferred += sorted(baked)
        summary.warnings += bake.warnings
        summary.bake = bake
    return summary


class _TransferContext:
    """Per-element sources of the output layout, shared by every primvar."""

    def __init__(self, edit_input: EditInput, mesh: SurfaceMesh, layout: OutputLayout):
        self.edit_input, self.mesh, self.layout = edit_input, mesh, layout
        self.new_points = np.flatnonzero(layout.point_source < 0)
        row_of_point = np.full(len(layout.points), -1, dtype=np.int64)
        row_of_point[layout.vertex_point] = np.arange(len(layout.vertex_point))
        self.new_point_rows = row_of_point[self.new_points]
        self.corner_source = layout.corner_source
        # Output points that are frozen input points: they keep every per-point value.
        self.frozen_points = np.zeros(len(layout.points), dtype=bool)
        frozen_input = edit_input.frozen_welded()[edit_input.point_to_welded]
        self.frozen_points[: len(frozen_input)] = frozen_input & (layout.point_source[: len(frozen_input)] >= 0)
        self._weights = None
        self._moved: dict[str, PrimvarData] = {}

    @property
    def corner_weights(self) -> np.ndarray:
        if self._weights is None:
            self._weights = parent_barycentrics(self.edit_input, self.layout)
        return self._weights

    def column(self, name: str) -> np.ndarray:
        return self.mesh.vertex_attrs[name].detach().cpu().numpy()[self.new_point_rows]

    def transfer(self, primvar: PrimvarData) -> PrimvarData:
        """`primvar` over the output's elements, computed once per primvar (the tangent frames
        read the texcoords that the primvar loop writes)."""
        if primvar.name not in self._moved:
            self._moved[primvar.name] = self._transferred(primvar)
        return self._moved[primvar.name]

    def _transferred(self, primvar: PrimvarData) -> PrimvarData:
        if primvar.interpolation in POINT_INTERPOLATIONS:
            new_values = None
            if len(self.new_points):
                new_values = (self.column(PRIMVAR_PREFIX + primvar.name) if primvar.values.dtype.kind == "f"
                              else self._nearest_point_values(primvar))
            return _move_elements(primvar, self.layout.point_source, new_values)
        if primvar.interpolation == UsdGeom.Tokens.faceVarying:
            return _move_elements(primvar, self.corner_source, self._interpolated_corners(primvar))
        return _move_elements(primvar, self.layout.face_source, None)

    def _nearest_point_values(self, primvar: PrimvarData) -> np.ndarray:
        """Each new point's value of a non-float per-point primvar (ids, flags): the value of its
        parent triangle's point nearest to it, as integer corner data takes; an average of ids
        would be a different id."""
        per_point = flattened(primvar).reshape(len(self.edit_input.points), -1)
        parent_points = self.edit_input.indices[self.edit_input.tri_corner[self.layout.new_parent_triangle]]
        nearest = np.take_along_axis(parent_points, np.argmax(self.corner_weights, axis=-1), axis=1)
        source = np.full(len(self.layout.points), -1, dtype=np.int64)
        source[self.layout.new_triangles.ravel()] = nearest.ravel()
        return per_point[source[self.new_points]]

    def _interpolated_corners(self, primvar: PrimvarData) -> np.ndarray:
        if not len(self.layout.new_triangles):
            return None
        per_corner = flattened(primvar).reshape(len(self.edit_input.indices), -1)
        parent_corners = self.edit_input.tri_corner[self.layout.new_parent_triangle]
        values = per_corner[parent_corners]  # (M, parent corner, C)
        if values.dtype.kind == "f":
            blended = np.einsum("mkp,mpc->mkc", self.corner_weights, values.astype(np.float64))
        else:
            nearest = np.argmax(self.corner_weights, axis=-1)  # (M, new corner)
            blended = np.take_along_axis(values, nearest[..., None], axis=1)
        return blended.reshape(-1, per_corner.shape[1]).astype(values.dtype)


def _move_elements(primvar: PrimvarData, element_source: np.ndarray, new_values) -> PrimvarData:
    """Re-lay `primvar` over output elements: source >= 0 copies that input element, -1 takes new rows in order.

    Indexed primvars keep their value array as a prefix and their indices on copied elements
    (one index per element, each picking elementSize values); new elements' values are appended.
    """
    size = primvar.element_size
    keep = element_source >= 0
    block = element_source[keep, None] * size + np.arange(size)
    new_count = int((~keep).sum())
    if primvar.indices is not None:
        indices = np.empty(len(element_source), dtype=np.int64)
        indices[keep] = primvar.indices[element_source[keep]]
        values = primvar.values[: primvar.num_value_elements() * size]
        if new_count:
            new_rows = np.asarray(new_values).reshape(new_count * size, *primvar.values.shape[1:])
            indices[~keep] = primvar.num_value_elements() + np.arange(new_count)
            values = np.concatenate([values, new_rows.astype(values.dtype)])
        return _replaced(primvar, values, indices)
    trailing = primvar.values.shape[1:]
    values = np.empty((len(element_source), size, *trailing), dtype=primvar.values.dtype)
    values[keep] = primvar.values[block]
    if new_count:
        values[~keep] = np.asarray(new_values).reshape(new_count, size, *trailing).astype(values.dtype)
    return _replaced(primvar, values.reshape(-1, *trailing), None)


def _replaced(primvar: PrimvarData, values: np.ndarray, indices) -> PrimvarData:
    return PrimvarData(primvar.name, primvar.type_name, primvar.interpolation, primvar.element_size, values, indices)


def _set_primvar(target: UsdGeom.Primvar, data: PrimvarData) -> None:
    target.Set(vt_array(data.type_name, data.values))
    if data.indices is not None:
        target.SetIndices(vt_int_array(data.indices))
    elif target.IsIndexed():
        target.BlockIndices()


def _block(target: UsdGeom.Primvar, summary: WriteSummary, message: str) -> None:
    target.GetAttr().Block()
    if target.IsIndexed():
        target.BlockIndices()
    summary.blocked.append(target.GetPrimvarName())
    summary.warnings.append(message)


def _author_normals(usd_mesh: UsdGeom.Mesh, context: _TransferContext, summary: WriteSummary) -> np.ndarray:
    """Normals keep their input values on frozen elements and are recomputed everywhere else.
    Returns the (C', 3) corner normals a renderer shades the output with: the first authored
    normals, or the recomputed ones where none are."""
    layout, edit_input = context.layout, context.edit_input
    fresh = vertex_normals(layout.points, layout.counts, layout.indices, edit_input.left_handed)
    shaded = None
    frozen_points = context.frozen_points
    sources = []
    if edit_input.normals is not None:
        sources.append((usd_mesh.GetNormalsAttr(), edit_input.normals, edit_input.normals_interpolation, None))
    if NORMALS in edit_input.primvars:
        primvar = edit_input.primvars[NORMALS]
        sources.append((None, flattened(primvar), primvar.interpolation, primvar))
    for attr, values, interpolation, primvar in sources:
        if interpolation in POINT_INTERPOLATIONS:
            out = fresh.copy()
            out[frozen_points] = values.reshape(-1, 3)[layout.point_source[frozen_points]]
        elif interpolation == UsdGeom.Tokens.faceVarying:
            out = fresh[layout.indices]
            kept = ~layout.fresh_corner
            out[kept] = values.reshape(-1, 3)[context.corner_source[kept]]
        elif interpolation == UsdGeom.Tokens.uniform:
            out = face_normals(layout.points, layout.counts, layout.indices, edit_input.left_handed)
            kept = ~layout.fresh_face
            out[kept] = values.reshape(-1, 3)[layout.face_source[kept]]
        else:
            summary.warnings.append(f"normals with {interpolation} interpolation are kept as authored")
            continue
        if shaded is None:
            shaded = _per_corner(out, interpolation, layout)
        array = Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(out, dtype=np.float32))
        if attr is not None:
            attr.Set(array)
        else:
            target = UsdGeom.PrimvarsAPI(usd_mesh.GetPrim()).GetPrimvar(NORMALS)
            target.Set(array)
            if target.IsIndexed():
                target.BlockIndices()
        summary.transferred.append("normals" if attr is not None else "primvars:normals")
    return fresh[layout.indices] if shaded is None else shaded


def _per_corner(values: np.ndarray, interpolation: str, layout: OutputLayout) -> np.ndarray:
    """(C', …) per-point, per-corner or per-face `values` of the output, spread over its corners."""
    if interpolation in POINT_INTERPOLATIONS:
        return values[layout.indices]
    if interpolation == UsdGeom.Tokens.uniform:
        return np.repeat(values, layout.counts, axis=0)
    return values


def _is_tangent_frame(primvar: PrimvarData) -> bool:
    width = primvar.values.shape[1] if primvar.values.ndim == 2 else 1
    shaped = (width in (3, 4)) if primvar.name == TANGENTS else (width == 3)
    return (primvar.name in (TANGENTS, BITANGENTS) and shaped and primvar.values.dtype.kind == "f"
            and primvar.element_size == 1 and primvar.interpolation in (*POINT_INTERPOLATIONS, UsdGeom.Tokens.faceVarying))


def _tangent_frames(context: _TransferContext, bake: BakeResult | None, corner_normals: np.ndarray,
                    summary: WriteSummary):
    """(tangents (C', 3), bitangent signs (C',), normals (C', 3)) of every output corner on the
    texture's uv set as it is written (baked or transferred), or None where the input carries
    no tangent frame or no uv set to build one on (then they are transferred, with a warning)."""
    edit_input, layout = context.edit_input, context.layout
    if not any(_is_tangent_frame(p) for p in edit_input.primvars.values()):
        return None
    uv_set = _tangent_uv_set(edit_input)
    if uv_set is None:
        summary.warnings.append("tangent frames without a texture-coordinate primvar to rebuild them on: interpolated")
        return None
    texcoords = bake.primvars[uv_set] if bake is not None and uv_set in bake.primvars else context.transfer(edit_input.primvars[uv_set])
    uv = _per_corner(flattened(texcoords).reshape(-1, 2), texcoords.interpolation, layout)
    triangles, _, tri_corner = triangulate(layout.counts, layout.indices)
    if edit_input.left_handed:
        triangles, tri_corner = triangles[:, OTHER_WINDING], tri_corner[:, OTHER_WINDING]
    tangents, signs = corner_tangents(layout.points, triangles, tri_corner, uv, corner_normals)
    return tangents, signs, corner_normals


def _tangent_uv_set(edit_input: EditInput) -> str | None:
    """TANGENT_UV_SET, or else the first texture-coordinate primvar of two values an element."""
    candidates = [name for name, p in edit_input.primvars.items()
                  if p.type_name.role == Sdf.ValueRoleNames.TextureCoordinate and p.values.ndim == 2 and p.values.shape[1] == 2
                  and p.element_size == 1 and p.interpolation in (*POINT_INTERPOLATIONS, UsdGeom.Tokens.faceVarying)]
    return TANGENT_UV_SET if TANGENT_UV_SET in candidates else next(iter(candidates), None)


def _rebuilt_frame(primvar: PrimvarData, context: _TransferContext, tangents: np.ndarray, signs: np.ndarray,
                   normals: np.ndarray) -> PrimvarData:
    """`primvar` (a tangent frame) with its input values on kept elements, as every primvar, and
    rebuilt ones where the surface or its uv changed: per corner as MikkTSpace has them, per
    point their normalised sum over the point's corners and the sign most of them have."""
    layout = context.layout
    if primvar.interpolation == UsdGeom.Tokens.faceVarying:
        source = np.where(layout.fresh_corner, -1, context.corner_source)
        t, sign, n = tangents[layout.fresh_corner], signs[layout.fresh_corner], normals[layout.fresh_corner]
    else:
        source = np.where(context.frozen_points, layout.point_source, -1)
        rows = source < 0
        t, sign, n = (values[rows] for values in point_tangents(tangents, signs, normals, layout.indices, len(layout.points)))
    if primvar.name == BITANGENTS:
        new_values = sign[:, None] * np.cross(n, t)
    elif primvar.values.shape[1] == 4:
        new_values = np.column_stack([t, sign])
    else:
        new_values = t
    return _move_elements(primvar, source, new_values)


def _author_skin(prim: Usd.Prim, context: _TransferContext) -> None:
    skin, layout = context.edit_input.skin, context.layout
    k = skin.influences
    indices = np.zeros((len(layout.points), k), dtype=np.int32)
    weights = np.zeros((len(layout.points), k), dtype=np.float32)
    kept = layout.point_source >= 0
    indices[kept] = skin.joint_indices[layout.point_source[kept]]
    weights[kept] = skin.joint_weights[layout.point_source[kept]]
    if len(context.new_points):
        dense = context.column(SKIN_WEIGHTS)
        if skin.constant and np.allclose(dense, skin.dense[0], atol=RIGID_WEIGHT_TOLERANCE):
            return  # a rigid binding: the input's one constant row still holds for every point
        new_idx, new_w = resparsify_weights(torch.from_numpy(dense), k)
        indices[~kept] = new_idx.numpy()
        weights[~kept] = new_w.numpy()
    elif skin.constant:
        return
    binding = UsdSkel.BindingAPI(prim)
    for primvar, values in ((binding.GetJointIndicesPrimvar(), Vt.IntArray.FromNumpy(indices.ravel())),
                            (binding.GetJointWeightsPrimvar(), Vt.FloatArray.FromNumpy(weights.ravel()))):
        primvar.Set(values)
        if primvar.IsIndexed():
            # The values are the flattened influences: a weaker layer's indices would scramble them.
            primvar.BlockIndices()
        if skin.constant:
            primvar.SetInterpolation(UsdGeom.Tokens.vertex)


def _author_blend_shapes(stage: Usd.Stage, context: _TransferContext, summary: WriteSummary) -> None:
    """Each shape's offsets and its inbetweens' over the output points, sparse over the points
    any of them moves: the inbetweens share the shape's pointIndices."""
    layout = context.layout
    kept = layout.point_source >= 0
    for shape in context.edit_input.blend_shapes:
        dense = {}
        for name, offsets in shape.columns().items():
            dense[name] = np.zeros((len(layout.points), 3), dtype=np.float32)
            dense[name][kept] = offsets[layout.point_source[kept]]
            if len(context.new_points):
                dense[name][~kept] = context.column(name)
        moved = np.flatnonzero(np.any([np.abs(d).max(axis=1) > 0 for d in dense.values()], axis=0))
        blend = UsdSkel.BlendShape(stage.GetPrimAtPath(shape.path))
        blend.GetOffsetsAttr().Set(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(dense[shape.column()][moved])))
        blend.GetPointIndicesAttr().Set(vt_int_array(moved))
        normal_offsets = [blend.GetNormalOffsetsAttr()]
        for name in shape.inbetweens:
            inbetween = blend.GetInbetween(name)
            inbetween.SetOffsets(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(dense[shape.column(name)][moved])))
            normal_offsets.append(inbetween.GetNormalOffsetsAttr())
        for attribute in normal_offsets:
            if attribute and attribute.HasAuthoredValue():
                attribute.Block()
                summary.warnings.append(f"{attribute.GetPath()}: blocked (recomputed by the renderer)")
        summary.transferred.append(shape.path)


def _author_subsets(stage: Usd.Stage, context: _TransferContext) -> None:
    """Face subsets follow their faces (new faces inherit the parent polygon); point subsets follow points."""
    layout, edit_input = context.layout, context.edit_input
    mesh_path = Sdf.Path(edit_input.prim_path)
    for subset in edit_input.subsets:
        if subset.element_type == UsdGeom.Tokens.face:
            member = np.zeros(len(edit_input.counts), dtype=bool)
            member[subset.indices] = True
            indices = np.flatnonzero(member[layout.face_source])
        elif subset.element_type == UsdGeom.Tokens.point:
            indices = _point_subset(subset.indices, layout, len(edit_input.points))
        else:
            continue
        prim = stage.GetPrimAtPath(mesh_path.AppendChild(subset.name))
        UsdGeom.Subset(prim).GetIndicesAttr().Set(vt_int_array(indices))


def _dropped_creases(edit_input: EditInput, layout: OutputLayout) -> list[list[int]]:
    """The input's crease edges (point pairs) that are no edge of the output's polygons. The
    subdivision attributes are left as authored: they address points, which keep their ids."""
    creases = edit_input.subdivision.crease_edges
    if not len(creases):
        return []
    kept = edge_ids(polygon_edges(layout.counts, layout.indices), creases, len(layout.points)) >= 0
    return creases[~kept].tolist()


def _point_subset(members: np.ndarray, layout: OutputLayout, num_input_points: int) -> np.ndarray:
    """Surviving members stay; a new point joins when a new face around it touches a member."""
    is_member = np.zeros(num_input_points, dtype=bool)
    is_member[members] = True
    out = np.zeros(len(layout.points), dtype=bool)
    kept = layout.point_source >= 0
    out[kept] = is_member[layout.point_source[kept]]
    if len(layout.new_triangles):
        touches_member = out[layout.new_triangles].any(axis=1)
        new_corners = layout.new_triangles[touches_member].ravel()
        out[new_corners[layout.point_source[new_corners] < 0]] = True
    return np.flatnonzero(out)
