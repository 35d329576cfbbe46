"""Triangle meshes, adjacency, welding, Laplacian, ROAR remeshing (no render/field/usd imports)."""

from magicclay.mesh.surface import SurfaceMesh

__all__ = ["SurfaceMesh"]
