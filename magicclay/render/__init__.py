"""magicclay.render: cameras, nvdiffrast-compatible rasterization ops, and the mesh renderer.

Image conventions: renderer outputs are (B, H, W, C) float32 with row 0 = top; the raw
`rasterize` / `interpolate` / `antialias` ops keep nvdiffrast's row 0 = bottom.
"""

from magicclay.render.camera import CameraRanges, Cameras, orbit_cameras, perspective, sample_cameras, to_clip
from magicclay.render.mesh_renderer import MeshColors, MeshTexture, face_normals, render_mesh, vertex_normals
from magicclay.render.raster import antialias, antialias_topology, interpolate, rasterize, texture

__all__ = [
    "CameraRanges",
    "Cameras",
    "MeshColors",
    "MeshTexture",
    "antialias",
    "antialias_topology",
    "face_normals",
    "interpolate",
    "orbit_cameras",
    "perspective",
    "rasterize",
    "render_mesh",
    "sample_cameras",
    "texture",
    "to_clip",
    "vertex_normals",
]
