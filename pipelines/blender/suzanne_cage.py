"""A subdivision cage as a studio's DCC writes it: Blender's Suzanne with a Subdivision Surface
modifier, exported by Blender's own USD exporter (catmullClark, the cage's 500 polygons, a
faceVarying st), and the same cage sculpted as an artist would, for a reference target.

    .venv-blender/bin/python pipelines/blender/suzanne_cage.py OUT_DIR [--sculpt nose|brow]

Writes OUT_DIR/suzanne.usda and OUT_DIR/suzanne-SCULPT.usda (same topology, points moved by a
smooth falloff around the feature), and prints the feature's centre and radius in the mesh's
local space as JSON (what `magicclay-usd select --sphere` takes). It imports nothing from
magicclay.
"""

from __future__ import annotations

import argparse
import json
import sys

import bpy
from mathutils import Vector

# Sculpts: (the feature's centre in Suzanne's local space, its falloff radius, the move at the
# centre). Suzanne looks along -Y; her nose tip is at (0, -0.83, -0.2).
SCULPTS = {
    "nose": (Vector((0.0, -0.83, -0.2)), 0.35, Vector((0.0, -0.25, -0.06))),
    "brow": (Vector((0.0, -0.75, 0.45)), 0.4, Vector((0.0, -0.12, 0.18))),
}
LEVELS = 2


def suzanne():
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.mesh.primitive_monkey_add()
    obj = bpy.context.active_object
    modifier = obj.modifiers.new("Subdivision", "SUBSURF")
    modifier.levels = modifier.render_levels = LEVELS
    return obj


def export(path: str) -> None:
    bpy.ops.wm.usd_export(filepath=path, export_subdivision="BEST_MATCH", export_uvmaps=True, export_materials=False)


def sculpt(obj, centre: Vector, radius: float, move: Vector) -> None:
    """Move every point within `radius` of `centre` by `move`, fading smoothly to zero at the radius."""
    for vertex in obj.data.vertices:
        t = (vertex.co - centre).length / radius
        if t < 1.0:
            vertex.co += move * (1.0 - t * t) ** 2


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("out")
    parser.add_argument("--sculpt", choices=sorted(SCULPTS), default="nose")
    args = parser.parse_args(sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:])
    centre, radius, move = SCULPTS[args.sculpt]
    obj = suzanne()
    export(f"{args.out}/suzanne.usda")
    sculpt(obj, centre, radius, move)
    export(f"{args.out}/suzanne-{args.sculpt}.usda")
    print(json.dumps({"centre": list(centre), "radius": radius}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
