"""Blender as a client: import a USD stage with Blender's own importer (bpy), report what Blender
made of it as JSON, optionally render a Cycles close-up (textured, or grey for the shape alone).

    .venv-blender/bin/python pipelines/blender/probe.py STAGE.usda OUT.json [--subdivision LEVELS [--no-limit] [--refined]] \
        [--render OUT.png --centre X,Y,Z --radius R --view X,Y,Z [--grey] [--wire]]

`--subdivision` imports subdivision surfaces as Blender does for an artist (a Subdivision Surface
modifier, `import_subdivision`) at LEVELS, and `--refined` adds the subdivided points and each
face corner's point and uv to the report (OpenSubdiv's answer, for the stencil tests).

Coordinates are Blender's (Z up: a Y-up stage's (x, y, z) lands at (x, -z, y)). It imports
nothing from magicclay: tests/interop compares Blender's view with the composed USD, and the
README's close-ups come from here.
"""

from __future__ import annotations

import argparse
import json
import sys

import bpy
from mathutils import Vector

# A close-up: the camera sits this many region radii from the centre, looking at it.
CAMERA_DISTANCE_RADII = 3.2
CAMERA_LENS_MM = 50.0
RENDER_SAMPLES = 24
RENDER_PIXELS = 512
GREY = (0.6, 0.6, 0.6, 1.0)
WIRE = (0.02, 0.02, 0.03, 1.0)
# The cage wire's thickness as a share of the object's largest dimension.
WIRE_THICKNESS = 0.001


def import_stage(path: str, levels: int | None = None, limit: bool = True, quality: int | None = None) -> None:
    bpy.ops.wm.read_factory_settings(use_empty=True)
    result = bpy.ops.wm.usd_import(filepath=path, import_skeletons=True, import_blendshapes=True, import_materials=True,
                                   import_subdivision=levels is not None)
    if "FINISHED" not in result:
        raise SystemExit(f"{path}: Blender's USD import failed: {result}")
    for modifier in _subdivision_modifiers():
        # The importer leaves the modifier at its own default levels.
        modifier.levels = modifier.render_levels = levels
        modifier.use_limit_surface = limit
        if quality is not None:
            modifier.quality = quality


def _subdivision_modifiers():
    return [m for obj in bpy.data.objects if obj.type == "MESH" for m in obj.modifiers if m.type == "SUBSURF"]


def refined(obj) -> dict:
    """The evaluated (subdivided) mesh in the object's space: points, and per face corner its
    point and (first layer's) uv."""
    mesh = obj.evaluated_get(bpy.context.evaluated_depsgraph_get()).to_mesh()
    uv = mesh.uv_layers[0].data if mesh.uv_layers else None
    return {
        "points": [list(v.co) for v in mesh.vertices],
        "faces": [list(p.vertices) for p in mesh.polygons],
        "corners": [[loop.vertex_index, *(uv[loop.index].uv if uv is not None else ())] for loop in mesh.loops],
    }


def describe() -> dict:
    meshes, armatures = {}, {}
    for obj in bpy.data.objects:
        if obj.type == "MESH":
            mesh = obj.data
            corners = [obj.matrix_world @ Vector(corner) for corner in obj.bound_box]
            meshes[obj.name] = {
                "bounds": [[min(c[i] for c in corners) for i in range(3)], [max(c[i] for c in corners) for i in range(3)]],
                "vertices": len(mesh.vertices),
                "faces": len(mesh.polygons),
                "uv_layers": [layer.name for layer in mesh.uv_layers],
                "vertex_groups": [group.name for group in obj.vertex_groups],
                "shape_keys": [key.name for key in mesh.shape_keys.key_blocks] if mesh.shape_keys else [],
                "armature": next((m.object.name for m in obj.modifiers if m.type == "ARMATURE" and m.object), None),
                "images": _images(obj),
                "face_sizes": _face_sizes(mesh),
                "modifiers": [_modifier(m) for m in obj.modifiers],
            }
        elif obj.type == "ARMATURE":
            armatures[obj.name] = {"bones": [bone.name for bone in obj.data.bones]}
    return {"meshes": meshes, "armatures": armatures}


def _face_sizes(mesh) -> dict:
    sizes = {}
    for polygon in mesh.polygons:
        sizes[str(len(polygon.vertices))] = sizes.get(str(len(polygon.vertices)), 0) + 1
    return sizes


def _modifier(modifier) -> dict:
    described = {"type": modifier.type}
    if modifier.type == "SUBSURF":
        described.update(levels=modifier.levels, boundary_smooth=modifier.boundary_smooth, uv_smooth=modifier.uv_smooth,
                         use_limit_surface=modifier.use_limit_surface)
    return described


def _images(obj) -> list[dict]:
    found = []
    for slot in obj.material_slots:
        if slot.material is None or slot.material.node_tree is None:
            continue
        for node in slot.material.node_tree.nodes:
            if node.type == "TEX_IMAGE" and node.image is not None:
                image = node.image
                found.append({"file": image.filepath, "source": image.source,
                              "tiles": sorted(tile.number for tile in image.tiles) if image.source == "TILED" else []})
    return found


def render(path: str, centre: Vector, radius: float, view: Vector, grey: bool, wire: bool = False) -> None:
    scene = bpy.context.scene
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = RENDER_SAMPLES
    scene.render.resolution_x = scene.render.resolution_y = RENDER_PIXELS
    scene.render.film_transparent = False
    if grey:
        material = bpy.data.materials.new("probe_grey")
        material.diffuse_color = GREY
        material.use_nodes = True
        material.node_tree.nodes["Principled BSDF"].inputs["Base Color"].default_value = GREY
        for obj in bpy.data.objects:
            if obj.type == "MESH":
                obj.data.materials.clear()
                obj.data.materials.append(material)
    if wire:
        _cage_wire()
    world = bpy.data.worlds.new("probe_world")
    world.color = (0.05, 0.05, 0.05)
    scene.world = world
    direction = view.normalized()
    camera = bpy.data.objects.new("probe_camera", bpy.data.cameras.new("probe_camera"))
    camera.data.lens = CAMERA_LENS_MM
    camera.location = centre + direction * radius * CAMERA_DISTANCE_RADII
    camera.rotation_euler = (centre - camera.location).to_track_quat("-Z", "Y").to_euler()
    scene.collection.objects.link(camera)
    scene.camera = camera
    for offset, energy in (((2.0, 1.0, 3.0), 900.0), ((-3.0, -1.0, 1.0), 300.0)):
        light = bpy.data.objects.new("probe_light", bpy.data.lights.new("probe_light", "AREA"))
        light.data.energy = energy * radius * radius
        light.data.size = radius * 2.0
        light.location = centre + Vector(offset) * radius * 2.0
        light.rotation_euler = (centre - light.location).to_track_quat("-Z", "Y").to_euler()
        scene.collection.objects.link(light)
    scene.render.filepath = path
    bpy.ops.render.render(write_still=True)


def _cage_wire() -> None:
    """The cage's edges as thin dark tubes over the subdivided surface, as an artist's viewport
    shows them: a copy of each subdivided mesh's cage, wireframed."""
    material = bpy.data.materials.new("probe_wire")
    material.diffuse_color = WIRE
    material.use_nodes = True
    material.node_tree.nodes["Principled BSDF"].inputs["Base Color"].default_value = WIRE
    for obj in [o for o in bpy.data.objects if o.type == "MESH" and any(m.type == "SUBSURF" for m in o.modifiers)]:
        cage = obj.copy()
        cage.data = obj.data.copy()
        cage.modifiers.clear()
        bpy.context.scene.collection.objects.link(cage)
        wire = cage.modifiers.new("probe_wire", "WIREFRAME")
        wire.thickness = WIRE_THICKNESS * max(obj.dimensions)
        wire.use_replace = True
        cage.data.materials.clear()
        cage.data.materials.append(material)


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("stage")
    parser.add_argument("report")
    parser.add_argument("--render")
    parser.add_argument("--centre", default="0,0,0", help="world-space centre of the close-up (Blender's Z-up frame)")
    parser.add_argument("--radius", type=float, default=1.0, help="radius of the region to frame")
    parser.add_argument("--view", default="0.35,-1,0.45", help="direction from the centre to the camera")
    parser.add_argument("--grey", action="store_true", help="render with one grey material (shape only)")
    parser.add_argument("--wire", action="store_true", help="draw the cage's edges over a subdivided surface")
    parser.add_argument("--subdivision", type=int, help="import subdivision surfaces, subdivided this many levels")
    parser.add_argument("--no-limit", action="store_true", help="the refined points, not their limit positions")
    parser.add_argument("--refined", action="store_true", help="report the subdivided points and corners")
    parser.add_argument("--quality", type=int, help="the modifier's quality (its limit surface's patch isolation; Blender's default 3)")
    args = parser.parse_args()
    import_stage(args.stage, args.subdivision, not args.no_limit, args.quality)
    report = describe()
    if args.refined:
        for obj in bpy.data.objects:
            if obj.type == "MESH":
                report["meshes"][obj.name]["refined"] = refined(obj)
    with open(args.report, "w") as stream:
        json.dump(report, stream)
    if args.render:
        centre, view = (Vector([float(v) for v in text.split(",")]) for text in (args.centre, args.view))
        render(args.render, centre, args.radius, view, args.grey, args.wire)
    return 0


if __name__ == "__main__":
    sys.exit(main())
