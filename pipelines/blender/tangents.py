"""Blender's MikkTSpace tangents of a triangle mesh, the oracle of tests/interop/test_tangent_oracle.py.

Usage (Blender's Python): python tangents.py IN.npz OUT.npz. IN holds points (N, 3), faces
(F, 3), uv (3F, 2) and normals (3F, 3) per corner; OUT gets tangents (3F, 3) and signs (3F,) per
corner, as `Mesh.calc_tangents` gives them with those custom normals on smooth faces.
"""

import sys

import bpy
import numpy as np

UV_MAP = "UVMap"


def main(source: str, destination: str) -> None:
    data = np.load(source)
    mesh = bpy.data.meshes.new("oracle")
    mesh.from_pydata(data["points"].tolist(), [], data["faces"].tolist())
    mesh.uv_layers.new(name=UV_MAP).data.foreach_set("uv", data["uv"].astype(np.float32).ravel())
    # Flat faces would hand MikkTSpace their face normals whatever the custom normals say.
    mesh.shade_smooth()
    mesh.normals_split_custom_set(data["normals"].tolist())
    # By name: a layer reference taken before the normals were set no longer points at the layer.
    mesh.calc_tangents(uvmap=UV_MAP)
    tangents = np.zeros(3 * len(mesh.loops), dtype=np.float32)
    mesh.loops.foreach_get("tangent", tangents)
    signs = np.zeros(len(mesh.loops), dtype=np.float32)
    mesh.loops.foreach_get("bitangent_sign", signs)
    np.savez(destination, tangents=tangents.reshape(-1, 3), signs=signs)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
