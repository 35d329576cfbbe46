"""Texture files through OpenImageIO: texels read and written with their colour encoding checked."""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
import OpenImageIO as oiio
from pxr import Ar

from magicclay.atomic import replace_file, temporary_path

TEXTURE_FORMATS = ("png", "exr")
# OpenImageIO 3.x colour-space names (aliases "sRGB" / "linear" map onto them).
OIIO_SRGB = "srgb_rec709_scene"
OIIO_LINEAR = "lin_rec709_scene"
SRGB, LINEAR = "srgb", "linear"
FORMAT_ENCODING = {"png": SRGB, "exr": LINEAR}
FORMAT_PIXEL_TYPE = {"png": "uint8", "exr": "half"}
OIIO_COLOR_SPACE = {SRGB: OIIO_SRGB, LINEAR: OIIO_LINEAR}
# UsdUVTexture.sourceColorSpace for a file of each encoding ("raw": no decoding, values are linear).
SOURCE_COLOR_SPACE = {SRGB: "sRGB", LINEAR: "raw"}
EIGHT_BIT = ("uint8",)


def write_texture(path: Path, texels: np.ndarray, texture_format: str, encoding: str = LINEAR) -> None:
    """Write (H, W, 3) float32 texels (row 0 at v = 0, values in `encoding`) to `path` atomically:
    PNG as 8-bit sRGB, EXR as half linear, with oiio:ColorSpace set and checked on read-back."""
    target = FORMAT_ENCODING[texture_format]
    buffer = oiio.ImageBuf(np.ascontiguousarray(np.clip(texels[::-1], 0.0, None), dtype=np.float32))
    if encoding != target:
        buffer = oiio.ImageBufAlgo.colorconvert(buffer, OIIO_COLOR_SPACE[encoding], OIIO_COLOR_SPACE[target])
    buffer.specmod().attribute("oiio:ColorSpace", OIIO_COLOR_SPACE[target])
    with temporary_path(path) as temp:
        if not buffer.write(str(temp), FORMAT_PIXEL_TYPE[texture_format]):
            raise OSError(f"{path}: OpenImageIO could not write the texture: {buffer.geterror()}")
        check_texture(temp, texture_format)
        replace_file(temp, path)


def check_texture(path: Path, texture_format: str) -> None:
    """Raise OSError unless `path` reads back with the bit depth and colour space of `texture_format`."""
    image = oiio.ImageInput.open(str(path))
    if image is None:
        raise OSError(f"{path}: OpenImageIO cannot open the texture: {oiio.geterror()}")
    spec = image.spec()
    image.close()
    space = spec.get_string_attribute("oiio:ColorSpace")
    expected = OIIO_COLOR_SPACE[FORMAT_ENCODING[texture_format]]
    if str(spec.format) != FORMAT_PIXEL_TYPE[texture_format] or not oiio.ColorConfig().equivalent(space, expected):
        raise OSError(f"{path}: reads back as {spec.format} {space!r}, expected {FORMAT_PIXEL_TYPE[texture_format]} {expected!r}")


def read_texels(path: str | Path) -> tuple[np.ndarray, oiio.ImageSpec]:
    """(H, W, C) float32 values as stored (row 0 at v = 0) and the spec of an image file."""
    buffer = oiio.ImageBuf(str(path))
    pixels = buffer.get_pixels(oiio.FLOAT)
    if pixels is None or buffer.has_error:
        raise OSError(f"{path}: OpenImageIO cannot read the texture: {buffer.geterror()}")
    return np.ascontiguousarray(pixels[::-1]), buffer.spec()


def asset_bytes(resolved_path: str) -> bytes:
    """The bytes of a resolved asset (plain file or a file inside a .usdz package)."""
    asset = Ar.GetResolver().OpenAsset(Ar.ResolvedPath(resolved_path))
    if asset is None:
        raise OSError(f"{resolved_path}: cannot open the texture asset")
    return asset.GetBuffer()


def stored_texels(data: bytes, suffix: str, source_color_space: str) -> tuple[np.ndarray, str]:
    """(H, W, C) float32 texels as stored (row 0 at v = 0) of an image file's bytes (`suffix`: its
    extension), and the encoding a UsdUVTexture with `source_color_space` decodes them with."""
    with tempfile.TemporaryDirectory() as folder:
        local = Path(folder) / f"original{suffix}"
        local.write_bytes(data)
        texels, spec = read_texels(local)
    return texels, _source_encoding(source_color_space, spec)


def linear_texels(texels: np.ndarray, encoding: str) -> np.ndarray:
    """(H, W, C) float32 `texels` in `encoding`, decoded to linear."""
    if encoding != SRGB:
        return texels
    return oiio.ImageBufAlgo.colorconvert(oiio.ImageBuf(np.ascontiguousarray(texels)), OIIO_SRGB, OIIO_LINEAR).get_pixels(oiio.FLOAT)


def _source_encoding(source_color_space: str, spec: oiio.ImageSpec) -> str:
    """How a UsdUVTexture decodes its file: as authored, or for 'auto' as the file declares
    (oiio:ColorSpace), else 8-bit files as sRGB and deeper ones as linear."""
    if source_color_space == "sRGB":
        return SRGB
    if source_color_space == "raw":
        return LINEAR
    declared = spec.get_string_attribute("oiio:ColorSpace")
    config = oiio.ColorConfig()
    for encoding, name in OIIO_COLOR_SPACE.items():
        if declared and config.equivalent(declared, name):
            return encoding
    return SRGB if str(spec.format) in EIGHT_BIT else LINEAR
