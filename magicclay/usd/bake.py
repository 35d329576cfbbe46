"""The bake of an edit's appearance: xatlas charts, baked tiles, texcoords and the material opinions.

Textured inputs: only the new triangles are unwrapped; their charts live in UDIM tile 1002
(u in [1, 2)) while the original UVs keep addressing tile 1001, which is the original texture
copied byte for byte (or converted texel for texel when the requested format differs), so no
original texel is ever resampled. The texcoord primvar becomes indexed faceVarying: its value
array keeps the original values as a prefix, frozen corners keep their indices, new corners
index the appended chart values. Untextured inputs get the whole mesh unwrapped into a new
single-tile texture and material, or a vertex `displayColor`. See docs/usd-textures.md.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable

import numpy as np
import torch
import torch.nn.functional as F
import xatlas
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from pxr import Sdf, Tf, Usd, UsdGeom, UsdShade

from magicclay.atomic import write_bytes
from magicclay.mesh.charts import patch_charts, uv_stretch
from magicclay.mesh.weld import weld
from magicclay.render.raster import interpolate, rasterize
from magicclay.usd.assets import define_textured_material
from magicclay.usd.images import FORMAT_ENCODING, LINEAR, SOURCE_COLOR_SPACE, TEXTURE_FORMATS, write_texture
from magicclay.usd.primvars import PrimvarData, vt_array, vt_int_array
from magicclay.usd.read import EditInput, flattened, triangulate
from magicclay.usd.shading import (
    UDIM_ORIGINAL,
    UDIM_PATTERN,
    StoredTile,
    TextureBinding,
    corner_value_ids,
    find_diffuse_texture,
    other_textures,
    read_tiles,
    udim_offset,
)
from magicclay.usd.transfer import OutputLayout

COLOR_MODES = ("texture", "displaycolor")
# The first edit's tile: tile 1001 shifted one unit along u.
UDIM_NEW = 1002
DEFAULT_RESOLUTION = 1024
# Untextured inputs: the kept faces address a block this many texels wide of this linear grey
# (UsdPreviewSurface's default diffuseColor), beside the atlas of the edited faces.
NEUTRAL_TEXELS = 8
UNTEXTURED_GREY = 0.18
# Tile 1002 takes the original's texel density: xatlas packs the charts at that many texels per
# unit length and sizes the tile to fit, up to this many texels a side (beyond, the charts are
# scaled into it and the density ratio in the quality figures shows the loss).
MAX_TILE_RESOLUTION = 8192
STRETCH_PERCENTILE = 95
# Texture samples per texel along each axis: the appearance field is averaged over them.
SUPERSAMPLE = 2
# Texels of colour grown outward from every chart so bilinear and mip lookups at chart
# borders never reach the background; xatlas keeps at least this gap between charts.
DILATION_TEXELS = 4
CHART_PADDING_TEXELS = DILATION_TEXELS
# Points per appearance-field call: bounds the memory a neural field needs at large tiles.
FIELD_CHUNK = 1 << 18
DISPLAY_COLOR = "displayColor"
BAKED_TEXCOORD = "st"
SPARE_TEXCOORD = "magicclay_st"
LOOKS_SCOPE = "MagicClayLooks"
UNIT_INTERVAL_INCLUSIVE = (0.0, 1.0)
# texCoord2f and float2 primvars both hold GfVec2f.
TEXCOORD_CPP_TYPE = "GfVec2f"

ColorFn = Callable[[torch.Tensor], torch.Tensor]


@dataclass(frozen=True)
class Appearance:
    """What to bake onto the edit.

    color_fn: (N, 3) float32 points in the mesh's local space, on `device` -> (N, 3) linear
    RGB in [0, 1] (values outside are clamped). texture_format: "png" (8-bit sRGB) or "exr"
    (half, linear). texture_resolution: texels per side of a baked tile; None matches the
    original texture's texel density (textured inputs) or takes DEFAULT_RESOLUTION. colors: "texture" or
    "displaycolor" (untextured inputs only: a vertex displayColor instead of a texture).
    transfer_from: the input's `FrozenTexture`; new faces near the input surface then keep its
    colours (`magicclay.usd.texture_transfer`); None bakes the field's colours everywhere.
    """

    color_fn: ColorFn
    texture_format: str = "png"
    texture_resolution: int | None = None
    colors: str = "texture"
    supersample: int = SUPERSAMPLE
    device: str | torch.device = "cpu"
    transfer_from: object | None = None

    def __post_init__(self):
        if self.texture_format not in TEXTURE_FORMATS:
            raise ValueError(f"texture_format must be one of {TEXTURE_FORMATS}, got {self.texture_format!r}")
        if self.colors not in COLOR_MODES:
            raise ValueError(f"colors must be one of {COLOR_MODES}, got {self.colors!r}")
        if (self.texture_resolution is not None and self.texture_resolution < 1) or self.supersample < 1:
            raise ValueError(f"texture_resolution and supersample must be positive, got {self.texture_resolution}, {self.supersample}")


@dataclass
class Charts:
    """A UV atlas of polygons: values (U, 2) float32 in [0, 1]², indices (M, 3) int64 into
    values over the polygons' fan triangles, corner_ids (C,) int64 into values per polygon
    corner, point (U,) int64: the mesh point each UV vertex sits on (xatlas splits at seams),
    size: the tile's (width, height) in texels, faces: how many polygons it holds."""

    values: np.ndarray
    indices: np.ndarray
    point: np.ndarray
    size: tuple[int, int]
    corner_ids: np.ndarray
    faces: int

    def figures(self, points: np.ndarray) -> dict:
        """uv_charts, charts_per_1000_faces and uv_stretch_p95 (the 95th percentile over faces of
        the ratio of the UV map's singular values: 1 = no stretch) of charts on `points` (N, 3)."""
        count, _ = connected_components(coo_matrix(
            (np.ones(self.indices.size), (np.repeat(self.indices[:, 0], 3), self.indices.ravel())),
            shape=(len(self.values),) * 2), directed=False)
        used = len(np.unique(self.indices))
        charts = count - (len(self.values) - used)
        return {"uv_charts": int(charts), "charts_per_1000_faces": 1000.0 * charts / max(self.faces, 1),
                "uv_stretch_p95": uv_stretch(points[self.point][self.indices], self.values[self.indices] * np.array(self.size),
                                             STRETCH_PERCENTILE)}


@dataclass
class TextureFile:
    """A texture to write beside the edit layer: `data` copied verbatim, or `texels` encoded.

    texels (H, W, 3) float32 with row 0 at v = 0 (USD's st origin is the bottom-left corner),
    in `encoding` (linear or sRGB-encoded values in [0, 1]).
    """

    name: str
    format: str
    data: bytes | None = None
    texels: np.ndarray | None = None
    encoding: str = LINEAR

    def write(self, folder: Path) -> Path:
        path = folder / self.name
        if self.data is not None:
            write_bytes(path, self.data)
        else:
            write_texture(path, self.texels, self.format, self.encoding)
        return path


@dataclass
class BakeResult:
    """USD opinions to author and textures to write for one edit."""

    primvars: dict[str, PrimvarData] = field(default_factory=dict)
    textures: list[TextureFile] = field(default_factory=list)
    texture_shader: str | None = None
    texture_file: str | None = None
    source_color_space: str | None = None
    new_material: str | None = None
    warnings: list[str] = field(default_factory=list)
    # Texture quality figures (`Charts.figures`, texel_density_ratio on textured inputs).
    figures: dict = field(default_factory=dict)

    @property
    def file_names(self) -> list[str]:
        return [t.name for t in self.textures]

    def write(self, folder: Path) -> list[Path]:
        """Write every texture into `folder` (the edit layer's folder), each atomically."""
        return [texture.write(folder) for texture in self.textures]

    def author(self, stage: Usd.Stage, mesh_path: str) -> None:
        """Author primvars and material opinions into the stage's edit target."""
        api = UsdGeom.PrimvarsAPI(stage.GetPrimAtPath(mesh_path))
        for name, data in self.primvars.items():
            primvar = api.CreatePrimvar(name, data.type_name, data.interpolation)
            primvar.Set(vt_array(data.type_name, data.values))
            if data.indices is not None:
                primvar.SetIndices(vt_int_array(data.indices))
            elif primvar.IsIndexed():
                primvar.BlockIndices()
        if self.new_material is not None:
            self._define_material(stage, mesh_path)
        elif self.texture_shader is not None:
            self._retarget_texture(stage)

    def _retarget_texture(self, stage: Usd.Stage) -> None:
        shader = UsdShade.Shader(stage.GetPrimAtPath(self.texture_shader))
        shader.GetInput("file").Set(Sdf.AssetPath(self.texture_file))
        shader.CreateInput("sourceColorSpace", Sdf.ValueTypeNames.Token).Set(self.source_color_space)

    def _define_material(self, stage: Usd.Stage, mesh_path: str) -> None:
        material = define_textured_material(stage, self.new_material, self.texture_file)
        # StReader and DiffuseTexture are the shader children define_textured_material creates.
        texcoord = next(iter(self.primvars))
        UsdShade.Shader(stage.GetPrimAtPath(f"{self.new_material}/StReader")).GetInput("varname").Set(texcoord)
        texture = UsdShade.Shader(stage.GetPrimAtPath(f"{self.new_material}/DiffuseTexture"))
        texture.GetInput("sourceColorSpace").Set(self.source_color_space)
        UsdShade.MaterialBindingAPI.Apply(stage.GetPrimAtPath(mesh_path)).Bind(material)


# --------------------------------------------------------------------------- unwrapping


def unwrap(points: np.ndarray, counts: np.ndarray, indices: np.ndarray, resolution: int | None = None,
           texels_per_unit: float | None = None) -> Charts:
    """Charts of polygons (counts (M,), indices (C,) int64 into points (N, 3) float32):
    `magicclay.mesh.charts` cuts and maps their fan triangles, never between two triangles of one
    polygon, xatlas packs them for a `resolution`² tile, or at `texels_per_unit` texels per unit
    length into a tile sized to fit (at most MAX_TILE_RESOLUTION a side). Face order and each
    face's corner order are kept: corner k of a face sits on its k-th point."""
    triangles, tri_face, tri_corner = triangulate(counts, indices)
    chart, corner_uv = patch_charts(points, triangles, tri_face)
    # One packing vertex per (chart, point, uv): charts stay connected inside and apart from each
    # other, and the two sides of a seam inside a chart keep their own uv. Ids are exact in float64.
    keys, vertex = np.unique(np.column_stack([np.repeat(chart, 3), triangles.ravel(), corner_uv.reshape(-1, 2)]),
                             axis=0, return_inverse=True)
    vertex = vertex.ravel()
    uv = keys[:, 2:].astype(np.float32)
    keys = keys[:, :2].astype(np.int64)
    atlas = xatlas.Atlas()
    atlas.add_mesh(np.ascontiguousarray(points[keys[:, 1]], dtype=np.float32), vertex.reshape(-1, 3).astype(np.uint32), uvs=uv)
    options = xatlas.ChartOptions()
    options.use_input_mesh_uvs = True
    pack = xatlas.PackOptions()
    pack.padding = CHART_PADDING_TEXELS
    pack.bilinear = True
    if texels_per_unit is not None:
        pack.texels_per_unit = texels_per_unit
        pack.max_chart_size = MAX_TILE_RESOLUTION - 2 * CHART_PADDING_TEXELS
    else:
        pack.resolution = resolution
    atlas.generate(options, pack)
    if texels_per_unit is not None and max(atlas.width, atlas.height) > MAX_TILE_RESOLUTION:
        return unwrap(points, counts, indices, resolution=MAX_TILE_RESOLUTION)
    if atlas.atlas_count != 1:
        raise RuntimeError(f"xatlas packed the charts into {atlas.atlas_count} atlases; expected one tile")
    vmapping, atlas_indices, uvs = atlas[0]
    if not np.array_equal(vmapping[atlas_indices], vertex.reshape(-1, 3)):
        raise RuntimeError("xatlas reordered face corners")
    atlas_indices = atlas_indices.astype(np.int64)
    corner_ids = np.empty(len(indices), dtype=np.int64)
    corner_ids[tri_corner.ravel()] = atlas_indices.ravel()
    return Charts(values=uvs.astype(np.float32), indices=atlas_indices, point=keys[vmapping.astype(np.int64), 1],
                  size=(int(atlas.width), int(atlas.height)), corner_ids=corner_ids, faces=len(counts))


# --------------------------------------------------------------------------- baking


def bake_texels(color_fn: ColorFn, points: torch.Tensor, uv: torch.Tensor, triangles: torch.Tensor,
                size: int | tuple[int, int], supersample: int = SUPERSAMPLE) -> torch.Tensor:
    """Rasterize charts in UV space and fill texels from the appearance field.

    points (U, 3) float32 and uv (U, 2) float in [0, 1]² per chart vertex, triangles (M, 3)
    int64, all on one device; size: the tile's side, or its (width, height). Returns (H, W, 3)
    float32 linear RGB, row 0 at v = 0, every texel filled: covered texels average `color_fn`
    over their covered supersamples, the next DILATION_TEXELS rings copy their neighbours,
    the rest of the tile takes the mean.
    """
    width, height = (size, size) if isinstance(size, int) else size
    rows, cols = height * supersample, width * supersample
    clip = torch.cat([uv.float() * 2.0 - 1.0, torch.zeros_like(uv[:, :1]), torch.ones_like(uv[:, :1])], dim=1)
    rast = rasterize(clip[None].float(), triangles, (rows, cols))
    covered = rast[0, ..., 3] > 0
    positions = interpolate(points[None].float(), rast, triangles)[0]
    colors = torch.zeros(rows, cols, 3, dtype=torch.float32, device=points.device)
    colors[covered] = evaluate_field(color_fn, positions[covered])
    weight = covered.float()[None, None]
    summed = F.avg_pool2d((colors * covered[..., None]).permute(2, 0, 1)[None], supersample)
    coverage = F.avg_pool2d(weight, supersample)
    texels = (summed / coverage.clamp_min(torch.finfo(torch.float32).tiny))[0].permute(1, 2, 0)
    return dilate(texels, coverage[0, 0] > 0)


def evaluate_field(color_fn: ColorFn, points: torch.Tensor) -> torch.Tensor:
    """(N, 3) float32 colours in [0, 1] of (N, 3) points, FIELD_CHUNK points per call."""
    chunks = [color_fn(chunk.contiguous().float()).float().clamp(0.0, 1.0) for chunk in points.split(FIELD_CHUNK)]
    return torch.cat(chunks) if chunks else points.new_zeros(0, 3)


def dilate(texels: torch.Tensor, filled: torch.Tensor, steps: int = DILATION_TEXELS) -> torch.Tensor:
    """Grow filled texels outward `steps` rings (each empty texel takes the mean of its filled
    8-neighbours), then give the remaining background the mean filled colour.

    texels (H, W, C) float, filled (H, W) bool. Returns a new (H, W, C) tensor."""
    out, filled = texels.clone(), filled.clone()
    kernel = torch.ones(1, 1, 3, 3, dtype=texels.dtype, device=texels.device)
    for _ in range(steps):
        mask = filled[None, None].to(texels.dtype)
        count = F.conv2d(mask, kernel, padding=1)[0, 0]
        sums = F.conv2d((out * filled[..., None]).permute(2, 0, 1)[:, None], kernel, padding=1)[:, 0].permute(1, 2, 0)
        grow = ~filled & (count > 0)
        out[grow] = sums[grow] / count[grow, None]
        filled = filled | grow
    if filled.any():
        out[~filled] = out[filled].mean(dim=0)
    return out


# --------------------------------------------------------------------------- textured inputs


def extended_texcoords(primvar: PrimvarData, edit_input: EditInput, layout: OutputLayout, charts: Charts,
                       new_tile: int = UDIM_NEW) -> PrimvarData:
    """Indexed faceVarying texcoords over the output: values = original values followed by the
    chart values moved into UDIM tile `new_tile`; kept corners keep their value ids, new
    corners index the appended values (the xatlas indices, offset)."""
    ids = corner_value_ids(primvar, edit_input)
    kept = ~layout.fresh_corner
    indices = np.empty(len(layout.corner_source), dtype=np.int64)
    indices[kept] = ids[layout.corner_source[kept]]
    indices[~kept] = len(primvar.values) + charts.corner_ids
    shifted = charts.values + np.array(udim_offset(new_tile), dtype=np.float32)
    values = np.concatenate([primvar.values, shifted.astype(primvar.values.dtype)])
    return PrimvarData(primvar.name, primvar.type_name, UsdGeom.Tokens.faceVarying, 1, values, indices)


def _usable_texcoord(primvar: PrimvarData | None) -> bool:
    return (
        primvar is not None
        and primvar.type_name.scalarType.cppTypeName == TEXCOORD_CPP_TYPE
        and primvar.element_size == 1
        and primvar.interpolation in (UsdGeom.Tokens.faceVarying, UsdGeom.Tokens.vertex, UsdGeom.Tokens.varying)
    )


def _frozen_outside_tile(primvar: PrimvarData, edit_input: EditInput, layout: OutputLayout) -> int:
    """Kept corners whose UVs leave tile 1001 ([0, 1]²): under UDIM they look up no tile."""
    ids = corner_value_ids(primvar, edit_input)[layout.corner_source[~layout.fresh_corner]]
    uv = primvar.values[ids]
    low, high = UNIT_INTERVAL_INCLUSIVE
    return int(((uv < low) | (uv > high)).any(axis=1).sum())


def _original_tile(binding: TextureBinding, stored: StoredTile, name: str, texture_format: str) -> TextureFile:
    """A tile of the original texture: its bytes when it already has the target format and
    encoding, else its texels converted (never resampled)."""
    suffix = Path(binding.authored_file).suffix
    if suffix.lower().lstrip(".") == texture_format and stored.encoding == FORMAT_ENCODING[texture_format]:
        return TextureFile(name=name, format=texture_format, data=stored.data)
    return TextureFile(name=name, format=texture_format, texels=stored.texels[..., :3], encoding=stored.encoding)


def texel_density(uv: np.ndarray, corners: np.ndarray, size: tuple[int, int]) -> float:
    """Texels per unit of surface area of triangles (T, 3, 3) mapped to uv (T, 3, 2) on a tile of
    size (width, height)."""
    texel_area = _triangle_areas(uv * np.array(size, dtype=np.float64)).sum()
    return float(texel_area / max(_triangle_areas(corners).sum(), np.finfo(np.float64).tiny))


def _triangle_areas(corners: np.ndarray) -> np.ndarray:
    """(T,) areas of (T, 3, D) triangles, D = 2 or 3."""
    corners = corners.astype(np.float64)
    a, b = corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]
    if corners.shape[-1] == 2:
        return 0.5 * np.abs(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0])
    return 0.5 * np.linalg.norm(np.cross(a, b), axis=1)


def bake_textured(stage: Usd.Stage, edit_input: EditInput, layout: OutputLayout, binding: TextureBinding,
                  appearance: Appearance, stem: str) -> BakeResult:
    """New triangles' charts baked into tile 1002 beside a copy of the original as tile 1001."""
    primvar = edit_input.primvars[binding.primvar]
    fmt = appearance.texture_format
    tile_name = f"{stem}.{UDIM_PATTERN}.{fmt}"
    result = BakeResult(texture_shader=binding.shader_path, texture_file=f"./{tile_name}",
                        source_color_space=SOURCE_COLOR_SPACE[FORMAT_ENCODING[fmt]])
    is_udim = UDIM_PATTERN in binding.authored_file
    tiles = edit_input.texture.tiles if edit_input.texture is not None else read_tiles(stage, binding)
    for tile, stored in tiles.items():
        copied = _original_tile(binding, stored, tile_name.replace(UDIM_PATTERN, str(tile)), fmt)
        if copied.data is None:
            result.warnings.append(f"tile {tile} is {stored.path} converted texel for texel to {fmt}")
        result.textures.append(copied)
    height, width = tiles[UDIM_ORIGINAL if UDIM_ORIGINAL in tiles else min(tiles)].texels.shape[:2]
    new_tile = max(tiles) + 1
    outside = 0 if is_udim else _frozen_outside_tile(primvar, edit_input, layout)
    if outside:
        result.warnings.append(f"{outside} kept corners of {binding.primvar} lie outside [0,1]²; under UDIM they sample no tile")
    result.warnings += [
        f"{path} also reads {binding.primvar}; its lookups on the new faces (tile {new_tile}) are not baked"
        for path in other_textures(stage, edit_input.material_binding, binding)
    ]
    if appearance.colors == "displaycolor":
        result.warnings.append("the input is textured: colors=displaycolor ignored, the new faces are baked into the texture")
    if layout.fresh_face.any():
        surface = edit_input.surface
        density = texel_density(edit_input.surface_corner_values(primvar), surface.points[surface.triangles], (width, height))
        charts, points = _fresh_charts(edit_input, layout, appearance.texture_resolution, float(np.sqrt(density)))
        texcoords = extended_texcoords(primvar, edit_input, layout, charts, new_tile)
        corners, uv = _painted(edit_input, layout, charts, points, texcoords, udim_offset(new_tile))
        result.figures = {**charts.figures(points),
                          "texel_density_ratio": texel_density(uv, corners, charts.size) / density,
                          "input_charts_per_1000_faces": kept_chart_rate(primvar, edit_input),
                          "input_uv_charts": input_region_charts(edit_input)}
        texels = _bake_surface(_transferred(appearance, edit_input), corners, uv, charts.size)
        result.textures.append(TextureFile(name=tile_name.replace(UDIM_PATTERN, str(new_tile)), format=fmt, texels=texels))
        result.primvars[binding.primvar] = texcoords
    return result


def input_region_charts(edit_input: EditInput) -> int:
    """How many charts the input's own selected polygons take when unwrapped as the bake unwraps
    fresh ones (welded, cut at creases, seamed, split): what the region needs before any edit (a
    low-poly cylinder's cap and its sides are pieces of their own)."""
    selected = edit_input.selected_faces
    corner = np.repeat(selected, edit_input.counts)
    welded = edit_input.point_to_welded[edit_input.indices[corner]]
    triangles, tri_face, _ = triangulate(edit_input.counts[selected], welded)
    points = edit_input.surface.points[: len(edit_input.points)] if edit_input.subdivided else edit_input.welded_points
    chart, _ = patch_charts(points, triangles, tri_face)
    return int(len(np.unique(chart)))


def kept_chart_rate(primvar: PrimvarData, edit_input: EditInput) -> float:
    """Charts per 1000 faces of the input's own texcoords on its kept faces: the faces joined
    through the texcoord values their corners share (a low-poly game asset's layout has charts of
    a few faces each, which new charts may match)."""
    kept = ~edit_input.selected_faces
    if not kept.any():
        return 0.0
    ids = corner_value_ids(primvar, edit_input)
    face = np.repeat(np.arange(len(edit_input.counts)), edit_input.counts)
    first = (np.cumsum(edit_input.counts) - edit_input.counts)[face]
    corner = kept[face]
    links = coo_matrix((np.ones(int(corner.sum())), (ids[first[corner]], ids[corner])), shape=(len(primvar.values),) * 2)
    count, labels = connected_components(links, directed=False)
    return 1000.0 * len(np.unique(labels[ids[corner]])) / int(kept.sum())


def _unwrapped_points(edit_input: EditInput, layout: OutputLayout) -> tuple[np.ndarray, np.ndarray]:
    """(the points the fresh polygons are unwrapped on, the id among them of each output point):
    the output's, welded where they coincide (the new surface is whole: a new triangle keeps its
    parent's authored point at an old UV seam, which would cut the patch along seams the fresh
    charts do not have; RiggedSimple's cap came out in 9 charts instead of 1), or for a
    subdivision cage the limit positions of its points (the surface a renderer textures, whose
    area sets the density)."""
    if edit_input.subdivided:
        limit = (edit_input.surface.refinement.stencil @ layout.points.astype(np.float64))[: len(layout.points)]
        return limit.astype(np.float32), np.arange(len(layout.points))
    welded, _, point_to_welded = weld(torch.from_numpy(layout.points), torch.zeros((0, 3), dtype=torch.long))
    return welded.numpy(), point_to_welded.numpy()


def _fresh_charts(edit_input: EditInput, layout: OutputLayout, resolution: int | None,
                  texels_per_unit: float | None) -> tuple[Charts, np.ndarray]:
    """(charts of the fresh faces, into a `resolution`² tile, else at `texels_per_unit`; the
    points they lie on, which `Charts.point` indexes)."""
    counts, indices = layout.fresh_polygons()
    points, ids = _unwrapped_points(edit_input, layout)
    if resolution is not None:
        return unwrap(points, counts, ids[indices], resolution=resolution), points
    return unwrap(points, counts, ids[indices], texels_per_unit=texels_per_unit), points


def _painted(edit_input: EditInput, layout: OutputLayout, charts: Charts, points: np.ndarray, texcoords: PrimvarData,
             offset: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """(corners (T, 3, 3), uv (T, 3, 2) in the tile's [0, 1]²) of the triangles the bake paints: the
    charts' fan triangles on their `points`, or on a subdivision cage its limit surface's
    triangles inside the fresh polygons with their texcoords refined as a renderer refines them."""
    if not edit_input.subdivided:
        return points[charts.point][charts.indices], charts.values[charts.indices]
    output = replace(edit_input, points=layout.points, counts=layout.counts, indices=layout.indices)
    surface = output.surface
    fresh = layout.fresh_face[surface.tri_face]
    uv = output.surface_corner_values(texcoords)[fresh] - np.array(offset, dtype=np.float32)
    return surface.points[surface.triangles[fresh]], uv


def _bake_surface(appearance: Appearance, corners: np.ndarray, uv: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """The tile of `size` painted from triangles (T, 3, 3) laid out at uv (T, 3, 2)."""
    device = torch.device(appearance.device)
    triangles = torch.arange(3 * len(corners), device=device).reshape(-1, 3)
    texels = bake_texels(appearance.color_fn, torch.from_numpy(np.ascontiguousarray(corners.reshape(-1, 3), dtype=np.float32)).to(device),
                         torch.from_numpy(np.ascontiguousarray(uv.reshape(-1, 2), dtype=np.float32)).to(device), triangles, size,
                         appearance.supersample)
    return texels.cpu().numpy()


def _transferred(appearance: Appearance, edit_input: EditInput) -> Appearance:
    """`appearance` whose colour function keeps the input's texture near the input surface."""
    from magicclay.usd.texture_transfer import TextureSource

    if appearance.transfer_from is None:
        return appearance
    surface = edit_input.surface
    source = TextureSource.of(surface.points, surface.triangles, edit_input.selected_surface_triangles, appearance.transfer_from)
    return appearance if source is None else replace(appearance, color_fn=source.blend(appearance.color_fn))


# --------------------------------------------------------------------------- untextured inputs


def bake_untextured(edit_input: EditInput, layout: OutputLayout, appearance: Appearance, stem: str) -> BakeResult:
    """A new material and texture, or a vertex displayColor. The texture holds an atlas of the
    new triangles (the faces the edit made or moved) and, in NEUTRAL_TEXELS columns on its
    right, a block of UNTEXTURED_GREY that every corner of the kept faces addresses: they keep
    the plain look of an untextured input, whatever the field holds far from the edit, and a
    large asset is never unwrapped as a whole."""
    if appearance.colors == "displaycolor":
        return bake_display_color(edit_input, layout, appearance)
    fmt = appearance.texture_format
    resolution = appearance.texture_resolution or DEFAULT_RESOLUTION
    values, corner_ids, texels = _new_atlas_with_neutral(appearance, edit_input, layout, resolution)
    indices = np.full(len(layout.corner_source), len(values) - 1, dtype=np.int64)
    indices[layout.fresh_corner] = corner_ids
    name = SPARE_TEXCOORD if BAKED_TEXCOORD in edit_input.primvars else BAKED_TEXCOORD
    texcoord = PrimvarData(name, Sdf.ValueTypeNames.TexCoord2fArray, UsdGeom.Tokens.faceVarying, 1, values, indices)
    file_name = f"{stem}.{fmt}"
    result = BakeResult(
        figures=texels.figures,
        primvars={name: texcoord},
        textures=[TextureFile(name=file_name, format=fmt, texels=texels.image)],
        texture_file=f"./{file_name}",
        source_color_space=SOURCE_COLOR_SPACE[FORMAT_ENCODING[fmt]],
        new_material=_material_path(edit_input.prim_path, stem),
    )
    if edit_input.material_binding is not None:
        result.warnings.append(f"{edit_input.material_binding} has no diffuse texture; bound a new baked material instead")
    return result


@dataclass
class _Baked:
    image: np.ndarray
    figures: dict


def _new_atlas_with_neutral(appearance: Appearance, edit_input: EditInput, layout: OutputLayout,
                            resolution: int) -> tuple[np.ndarray, np.ndarray, _Baked]:
    """(uv values (U+1, 2) whose last entry is the neutral block's centre, the fresh corners'
    value ids (C_fresh,), the baked tile and the atlas figures)."""
    if not layout.fresh_face.any():
        image = np.full((resolution, NEUTRAL_TEXELS, 3), UNTEXTURED_GREY, dtype=np.float32)
        return np.array([[0.5, 0.5]], dtype=np.float32), np.zeros(0, dtype=np.int64), _Baked(image, {})
    charts, points = _fresh_charts(edit_input, layout, resolution, None)
    width, height = charts.size
    squeeze = np.array([width / (width + NEUTRAL_TEXELS), 1.0], dtype=np.float32)
    squeezed = replace(charts, values=charts.values * squeeze, size=(width + NEUTRAL_TEXELS, height))
    neutral_centre = (width + NEUTRAL_TEXELS / 2) / (width + NEUTRAL_TEXELS)
    values = np.concatenate([squeezed.values, np.array([[neutral_centre, 0.5]], dtype=np.float32)])
    texcoord = PrimvarData(BAKED_TEXCOORD, Sdf.ValueTypeNames.TexCoord2fArray, UsdGeom.Tokens.faceVarying, 1, values,
                           np.where(layout.fresh_corner, 0, len(values) - 1).astype(np.int64))
    texcoord.indices[layout.fresh_corner] = charts.corner_ids
    corners, uv = _painted(edit_input, layout, squeezed, points, texcoord, (0, 0))
    image = _bake_surface(appearance, corners, uv, squeezed.size)
    image[:, width:] = UNTEXTURED_GREY
    figures = {**charts.figures(points), "input_uv_charts": input_region_charts(edit_input)}
    return values, charts.corner_ids, _Baked(image, figures)


def _material_path(mesh_path: str, stem: str) -> str:
    root = Sdf.Path(mesh_path).GetPrefixes()[0]
    return str(root.AppendChild(LOOKS_SCOPE).AppendChild(Tf.MakeValidIdentifier(stem)))


def bake_display_color(edit_input: EditInput, layout: OutputLayout, appearance: Appearance) -> BakeResult:
    """Vertex displayColor from the field: on every point, or only on new points when the input
    already has a vertex displayColor (its values on kept points stay)."""
    result = BakeResult()
    existing = edit_input.primvars.get(DISPLAY_COLOR)
    new = layout.point_source < 0
    if existing is not None and existing.interpolation not in (UsdGeom.Tokens.vertex, UsdGeom.Tokens.varying):
        result.warnings.append(f"displayColor is {existing.interpolation}; kept as authored, not baked")
        return result
    targets = new if existing is not None else np.ones(len(layout.points), dtype=bool)
    colors = np.zeros((len(layout.points), 3), dtype=np.float32)
    if existing is not None:
        colors[~new] = flattened(existing).reshape(-1, 3)[layout.point_source[~new]]
    if targets.any():
        device = torch.device(appearance.device)
        colors[targets] = evaluate_field(appearance.color_fn, torch.from_numpy(layout.points[targets]).to(device)).cpu().numpy()
    interpolation = existing.interpolation if existing is not None else UsdGeom.Tokens.vertex
    result.primvars[DISPLAY_COLOR] = PrimvarData(DISPLAY_COLOR, Sdf.ValueTypeNames.Color3fArray, interpolation, 1, colors, None)
    return result


# --------------------------------------------------------------------------- entry point


def plan_bake(stage: Usd.Stage, edit_input: EditInput, layout: OutputLayout, appearance: Appearance, stem: str) -> BakeResult:
    """Everything the edit `stem` (its edit id) needs for its appearance; nothing is written yet.

    Textured inputs (a diffuse UsdUVTexture reading a usable float2 texcoord primvar) get UDIM
    tiles; anything else is treated as untextured.
    """
    binding = find_diffuse_texture(stage, edit_input.material_binding)
    usable = binding is not None and _usable_texcoord(edit_input.primvars.get(binding.primvar))
    if usable and (binding.resolved_file or UDIM_PATTERN in binding.authored_file):
        return bake_textured(stage, edit_input, layout, binding, appearance, stem)
    return bake_untextured(edit_input, layout, appearance, stem)
