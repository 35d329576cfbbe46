"""The input's diffuse texture as its material network binds it: shaders, texcoords, tile files, texels."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pxr import Usd, UsdGeom, UsdShade

from magicclay.errors import InputError
from magicclay.usd.images import asset_bytes, linear_texels, stored_texels
from magicclay.usd.primvars import PrimvarData
from magicclay.usd.read import EditInput, read_edit_input
from magicclay.usd.stage import open_stage

UDIM_PATTERN = "<UDIM>"
UDIM_ORIGINAL = 1001
UDIM_DIGITS = 4
# UDIM tiles run ten to a row along u, then up a row in v: 1001 + u + 10 v.
UDIM_ROW = 10


@dataclass
class TextureBinding:
    """The diffuse UsdUVTexture of the bound material and the texcoord primvar it reads."""

    shader_path: str
    primvar: str
    authored_file: str
    resolved_file: str
    source_color_space: str


def find_diffuse_texture(stage: Usd.Stage, material_path: str | None) -> TextureBinding | None:
    """The UsdUVTexture feeding UsdPreviewSurface.diffuseColor through a UsdPrimvarReader_float2."""
    if material_path is None:
        return None
    surface = UsdShade.Material(stage.GetPrimAtPath(material_path)).ComputeSurfaceSource()[0]
    texture = _connected_shader(surface, "diffuseColor") if surface else None
    if texture is None or texture.GetIdAttr().Get() != "UsdUVTexture":
        return None
    reader = _connected_shader(texture, "st")
    if reader is None or reader.GetIdAttr().Get() != "UsdPrimvarReader_float2":
        return None
    varname, file_path = _varname(reader), texture.GetInput("file").Get()
    if varname is None or file_path is None:
        return None
    space = texture.GetInput("sourceColorSpace")
    return TextureBinding(
        shader_path=str(texture.GetPath()),
        primvar=str(varname),
        authored_file=file_path.path,
        resolved_file=file_path.resolvedPath,
        source_color_space=str(space.Get()) if space and space.Get() else "auto",
    )


def other_textures(stage: Usd.Stage, material_path: str, binding: TextureBinding) -> list[str]:
    """Paths of the material's other UsdUVTextures that read the same texcoord primvar."""
    found = []
    for prim in Usd.PrimRange(stage.GetPrimAtPath(material_path)):
        shader = UsdShade.Shader(prim)
        if not shader or shader.GetIdAttr().Get() != "UsdUVTexture" or str(prim.GetPath()) == binding.shader_path:
            continue
        reader = _connected_shader(shader, "st")
        if reader is not None and _varname(reader) == binding.primvar:
            found.append(str(prim.GetPath()))
    return found


def _varname(reader: UsdShade.Shader) -> str | None:
    varname = reader.GetInput("varname")
    return str(varname.Get()) if varname and varname.Get() else None


def _connected_shader(shader: UsdShade.Shader, input_name: str) -> UsdShade.Shader | None:
    shader_input = shader.GetInput(input_name)
    if not shader_input:
        return None
    sources, _ = shader_input.GetConnectedSources()
    return UsdShade.Shader(sources[0].source.GetPrim()) if sources else None


def corner_value_ids(primvar: PrimvarData, edit_input: EditInput) -> np.ndarray:
    """(C,) the value each input face-vertex looks up, for faceVarying or vertex data."""
    if primvar.interpolation == UsdGeom.Tokens.faceVarying:
        return primvar.indices if primvar.indices is not None else np.arange(len(edit_input.indices))
    per_point = primvar.indices if primvar.indices is not None else np.arange(len(edit_input.points))
    return per_point[edit_input.indices]


def udim_offset(tile: int) -> tuple[int, int]:
    """(u, v): where UDIM tile `tile` lies, in whole units from tile 1001's [0, 1]²."""
    v, u = divmod(tile - UDIM_ORIGINAL, UDIM_ROW)
    return u, v


def existing_tiles(stage: Usd.Stage, binding: TextureBinding) -> dict[int, str]:
    """UDIM number -> absolute path of every tile of a `<UDIM>` texture (an earlier edit's)."""
    file_input = UsdShade.Shader(stage.GetPrimAtPath(binding.shader_path)).GetInput("file")
    layer = file_input.GetAttr().GetPropertyStack(Usd.TimeCode.Default())[0].layer
    folder, name = os.path.split(layer.ComputeAbsolutePath(binding.authored_file))
    head, tail = name.split(UDIM_PATTERN, 1)
    tiles = {}
    for entry in os.listdir(folder) if os.path.isdir(folder) else []:
        number = entry[len(head): len(entry) - len(tail)] if entry.startswith(head) and entry.endswith(tail) else ""
        if len(number) == UDIM_DIGITS and number.isdigit():
            tiles[int(number)] = os.path.join(folder, entry)
    if not tiles:
        raise InputError(f"{binding.shader_path}: no tile of {binding.authored_file} exists")
    return tiles


@dataclass(frozen=True)
class StoredTile:
    """One texture file as read: its bytes, texels (H, W, C) float32 as stored (row 0 at v = 0)
    and the encoding its UsdUVTexture decodes them with."""

    path: str
    data: bytes
    texels: np.ndarray
    encoding: str


def read_tiles(stage: Usd.Stage, binding: TextureBinding) -> dict[int, StoredTile]:
    """Every tile of the bound texture by UDIM number (a plain texture is tile 1001), each file
    read once: the optimisation draws them and the bake copies them."""
    is_udim = UDIM_PATTERN in binding.authored_file
    sources = existing_tiles(stage, binding) if is_udim else {UDIM_ORIGINAL: binding.resolved_file}
    tiles = {}
    for tile, source in sorted(sources.items()):
        if not source:
            raise InputError(f"{binding.shader_path}: texture {binding.authored_file} does not resolve to a file")
        try:
            data = asset_bytes(source)
            tiles[tile] = StoredTile(source, data, *stored_texels(data, Path(binding.authored_file).suffix, binding.source_color_space))
        except OSError:
            raise InputError(f"{binding.shader_path}: texture {source}: OpenImageIO cannot read it") from None
    return tiles


@dataclass
class FrozenTexture:
    """The input's diffuse texture, for drawing kept faces during the optimisation so that the
    appearance field learns the colours around the selection (the new faces are baked from it).

    uv (T, 3, 2) float32 coordinates into `image` of every corner of the input's surface
    triangles (v up; `EditInput.surface`: a subdivision surface's refined ones); image (H, W, 3)
    float32 linear, row 0 = top: the texture itself, or for a UDIM texture every tile side by
    side (an atlas); usable (T,) bool: triangles whose corners address it (within one existing
    tile); tiles: the files as read, by UDIM number.
    """

    uv: np.ndarray
    image: np.ndarray
    usable: np.ndarray
    tiles: dict[int, StoredTile]


def read_textured_input(stage_or_path, prim_path: str | None = None, selection: str | None = None,
                        **options) -> EditInput:
    """`read_edit_input` (its `options` too) with the texels of the mesh's bound diffuse texture
    read into `EditInput.texture`, as an edit needs them."""
    stage = stage_or_path if isinstance(stage_or_path, Usd.Stage) else open_stage(stage_or_path)
    edit_input = read_edit_input(stage, prim_path, selection, **options)
    edit_input.texture = frozen_texture(stage, edit_input)
    return edit_input


def frozen_texture(stage: Usd.Stage, edit_input: EditInput) -> FrozenTexture | None:
    """The bound diffuse texture as a `FrozenTexture`, or None for untextured inputs."""
    binding = find_diffuse_texture(stage, edit_input.material_binding)
    if binding is None or binding.primvar not in edit_input.primvars:
        return None
    uv = edit_input.surface_corner_values(edit_input.primvars[binding.primvar]).astype(np.float32)
    tiles = read_tiles(stage, binding)
    linear = {tile: linear_texels(stored.texels, stored.encoding)[..., :3] for tile, stored in tiles.items()}
    if UDIM_PATTERN not in binding.authored_file:
        # read_texels puts v = 0 in row 0; the renderer's images have row 0 at the top.
        image = np.ascontiguousarray(linear[UDIM_ORIGINAL][::-1], dtype=np.float32)
        return FrozenTexture(uv=uv, image=image, usable=np.ones(len(uv), dtype=bool), tiles=tiles)
    image, atlas_uv, usable = udim_atlas(linear, uv)
    return FrozenTexture(uv=atlas_uv, image=image, usable=usable, tiles=tiles)


# Texels of edge copy around each tile of an atlas, so bilinear lookups never reach a neighbour.
ATLAS_PADDING = 1
# How far (in UV units) a corner may stand outside its triangle's tile and still be in it.
TILE_TOLERANCE = 1e-6


def udim_atlas(tiles: dict[int, np.ndarray], uv: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """UDIM tiles (H, W, 3 linear, row 0 at v = 0) side by side in one image, and corner
    coordinates `uv` (T, 3, 2) moved into it: (image (H', W', 3) row 0 = top, uv (T, 3, 2) v up,
    usable (T,) bool: the triangles inside one tile that exists)."""
    numbers = sorted(tiles)
    heights = [tiles[n].shape[0] + 2 * ATLAS_PADDING for n in numbers]
    widths = [tiles[n].shape[1] + 2 * ATLAS_PADDING for n in numbers]
    image = np.zeros((max(heights), sum(widths), 3), dtype=np.float32)
    lefts = np.cumsum([0, *widths[:-1]])
    for number, left, height, width in zip(numbers, lefts, heights, widths):
        padded = np.pad(tiles[number][::-1], ((ATLAS_PADDING,) * 2, (ATLAS_PADDING,) * 2, (0, 0)), mode="edge")
        image[:height, left:left + width] = padded
    cell = np.floor(uv.mean(axis=1)).astype(np.int64)
    local = uv - cell[:, None, :]
    inside = ((local >= -TILE_TOLERANCE) & (local <= 1.0 + TILE_TOLERANCE)).all(axis=(1, 2))
    number = UDIM_ORIGINAL + cell[:, 0] + UDIM_ROW * cell[:, 1]
    slot = np.searchsorted(numbers, number).clip(max=len(numbers) - 1)
    usable = inside & (cell[:, 0] >= 0) & (cell[:, 0] < UDIM_ROW) & (cell[:, 1] >= 0) & (np.asarray(numbers)[slot] == number)
    size = np.array([[tiles[n].shape[1], tiles[n].shape[0]] for n in numbers], dtype=np.float64)[slot][:, None, :]
    columns = lefts[slot][:, None] + ATLAS_PADDING + local[..., 0] * size[..., 0]
    rows = ATLAS_PADDING + (1.0 - local[..., 1]) * size[..., 1]  # from the top
    atlas = np.stack([columns / image.shape[1], 1.0 - rows / image.shape[0]], axis=-1).astype(np.float32)
    return image, np.where(usable[:, None, None], atlas, 0.0).astype(np.float32), usable
