"""magicclay.field: hash-grid encoding, SDF + appearance field, fitting an SDF to a mesh."""

from magicclay.field.fit import FitConfig, fit_sdf, fit_sdf_network, mesh_sdf_samples, sample_surface
from magicclay.field.hashgrid import HashGrid, HashGridConfig
from magicclay.field.sdf import FieldConfig, SDFField, SDFNetwork, SDFOf, SphereSDF
from magicclay.field.winding import cluster_faces, signed_distance, unsigned_distance, winding_number

__all__ = [
    "FieldConfig", "FitConfig", "HashGrid", "HashGridConfig", "SDFField", "SDFNetwork", "SDFOf", "SphereSDF",
    "cluster_faces", "fit_sdf", "fit_sdf_network", "mesh_sdf_samples", "sample_surface", "signed_distance",
    "unsigned_distance", "winding_number",
]
