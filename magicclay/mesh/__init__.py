"""Triangle meshes, adjacency, welding, Laplacian, ROAR remeshing (no render/field/usd imports)."""

from magicclay.mesh.adjacency import MeshAdjacency, build_adjacency, uniform_laplacian
from magicclay.mesh.attributes import resparsify_weights
from magicclay.mesh.optim import MeshAdamConfig, adam_step, strip_state
from magicclay.mesh.roar import RoarConfig, RoarStats, cleanup_flipped_faces, roar_round
from magicclay.mesh.surface import SurfaceMesh, frozen_from_selection

__all__ = [
    "MeshAdamConfig",
    "MeshAdjacency",
    "RoarConfig",
    "RoarStats",
    "SurfaceMesh",
    "adam_step",
    "build_adjacency",
    "cleanup_flipped_faces",
    "frozen_from_selection",
    "resparsify_weights",
    "roar_round",
    "strip_state",
    "uniform_laplacian",
]
