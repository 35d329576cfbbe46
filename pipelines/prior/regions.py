"""Procedural region scenes of the bundled shape prior: a part grown inside a selected region
of a larger host, seen the way a region-framed edit sees a selection (magicclay.hybrid.region).

A whole-object prior sees a selected head on an animal as an unknown shape and pulls every
view toward a ball (docs/experiments.md). These scenes teach the same captions about the
region in the middle of the frame: "a horn on top" grows a horn out of the region's top, "flat
top" presses the region's top onto a plane, "spiky" and "bumpy" put spikes or bumps inside it,
"two ears" puts two ears on its upper sides. Outside the region the host is untouched, as the
freeze loss keeps it in an edit.

A host is a four-legged creature (a body, a neck, a head, sometimes legs and small horns or
ears of its own) or one of shapes.BASES; the region is a ball on the front of the head, from
the face up to the forehead (or on the base's upper half). Y up, random only through the numpy generator it is given.
"""

from __future__ import annotations

import numpy as np
import trimesh

import shapes

REGION_PARTS = ("horn", "ears", "spiky", "bumpy", "flat_top")
# Share of scenes whose region is left as it is (their caption is the empty prompt).
PLAIN_FRACTION = 0.15
# Share of hosts that are a creature rather than one of shapes.BASES.
CREATURE_FRACTION = 0.7
HEAD_SUBDIVISIONS = 4  # the head carries the region: fine enough for a smooth flat top
# Region radius against the head's largest radius (a creature) or the base's (1).
REGION_RADIUS = {"creature": (0.7, 1.0), "base": (0.35, 0.55)}
# Parts stay inside this fraction of the region radius, so its border is never touched.
INNER = 0.7
# A creature's region faces forward (−Z) and rises by this much: a face and forehead, below the
# top of the head, where its own horns or ears (in this share of creatures) already stand.
REGION_RISE = (0.0, 0.9)
OWN_HORNS_FRACTION = 0.8
# A region's horn leans from the surface's normal toward straight up by this weight of "up".
HORN_UPRIGHTNESS = (0.5, 1.5)


def _ellipsoid(radii, centre, subdivisions: int = shapes.SPHERE_SUBDIVISIONS) -> trimesh.Trimesh:
    sphere = trimesh.creation.icosphere(subdivisions=subdivisions)
    sphere.apply_scale(radii)
    sphere.apply_translation(centre)
    return sphere


def _creature(rng: np.random.Generator) -> tuple[list[trimesh.Trimesh], trimesh.Trimesh]:
    """(every piece of a creature, its head) facing −Z."""
    body_radii = rng.uniform((0.45, 0.35, 0.75), (0.65, 0.5, 1.05))
    head_radii = rng.uniform((0.22, 0.22, 0.28), (0.32, 0.32, 0.42))
    head_centre = np.array([0.0, rng.uniform(0.3, 0.65), -body_radii[2] - rng.uniform(0.1, 0.3)])
    head = _ellipsoid(head_radii, head_centre, HEAD_SUBDIVISIONS)
    neck_centre = (head_centre + np.array([0.0, 0.1, -body_radii[2] * 0.7])) / 2
    neck = _ellipsoid(rng.uniform((0.18, 0.2, 0.3), (0.26, 0.3, 0.4)), neck_centre)
    pieces = [_ellipsoid(body_radii, (0.0, 0.0, 0.0)), neck, head]
    if rng.random() < 0.7:
        height = rng.uniform(0.4, 0.7)
        for x in (-1.0, 1.0):
            for z in (-1.0, 1.0):
                leg = trimesh.creation.cylinder(radius=rng.uniform(0.08, 0.14), height=height,
                                                sections=shapes.CYLINDER_SECTIONS)
                leg.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1.0, 0.0, 0.0]))
                leg.apply_translation((x * 0.6 * body_radii[0], -body_radii[1] - height / 2 + 0.1, z * 0.6 * body_radii[2]))
                pieces.append(leg)
    if rng.random() < OWN_HORNS_FRACTION:  # its own small horns or ears at the back of the head
        size = float(head_radii.max())
        for side in (-1.0, 1.0):
            direction = np.array([side * 0.6, 1.0, 0.5])
            point = head_centre + head_radii * direction / np.linalg.norm(direction)
            pieces.append(shapes.cone(point, direction, rng.uniform(0.1, 0.2) * size, rng.uniform(0.3, 0.6) * size, 0.1 * size))
    return pieces, head


def _host(rng: np.random.Generator) -> tuple[list[trimesh.Trimesh], trimesh.Trimesh, tuple[float, float], np.ndarray]:
    """(pieces, the piece carrying the region, region radius range, the direction of the region
    from that piece's centre)."""
    if rng.random() < CREATURE_FRACTION:
        pieces, head = _creature(rng)
        direction = np.array([rng.uniform(-0.3, 0.3), rng.uniform(*REGION_RISE), -1.0])
        return pieces, head, REGION_RADIUS["creature"], direction / np.linalg.norm(direction)
    base = shapes.base_mesh(str(rng.choice([b for b in shapes.BASES if b != "ring"])), rng)
    return [base], base, REGION_RADIUS["base"], shapes.tilted_up(rng, 0.6)


def _horn(points, normals, inner, radius: float, rng: np.random.Generator) -> list[trimesh.Trimesh]:
    """A cone out of the region's top, leaning from the surface's normal there toward up."""
    up = shapes.tilted_up(rng, 0.3)
    index = int(np.argmax(np.where(inner, points @ up, -np.inf)))
    axis = up * rng.uniform(*HORN_UPRIGHTNESS) + normals[index]
    return [shapes.cone(points[index], axis, rng.uniform(0.25, 0.4) * radius, rng.uniform(0.8, 1.4) * radius, 0.2 * radius)]


def _ears(points, normals, inner, radius: float, rng: np.random.Generator) -> list[trimesh.Trimesh]:
    """Two cones on the region's upper left and right."""
    ears = []
    for side in (-1.0, 1.0):
        index = int(np.argmax(np.where(inner, points @ np.array([side * 0.8, 1.0, 0.0]), -np.inf)))
        axis = normals[index] + np.array([0.0, 1.0, 0.0])
        ears.append(shapes.cone(points[index], axis, rng.uniform(0.15, 0.25) * radius, rng.uniform(0.5, 0.8) * radius,
                                0.1 * radius))
    return ears


def _scattered(part: str, points, normals, inner, radius: float, rng: np.random.Generator) -> list[trimesh.Trimesh]:
    """Spikes (cones along the normal) or bumps (half-buried balls) at random inner points."""
    candidates = np.flatnonzero(inner)
    picks = rng.choice(candidates, size=min(len(candidates), int(rng.integers(6, 12))), replace=False)
    extra = []
    for index in picks:
        if part == "spiky":
            extra.append(shapes.cone(points[index], normals[index], 0.12 * radius, rng.uniform(0.4, 0.6) * radius,
                                     0.05 * radius))
        else:
            bump = trimesh.creation.icosphere(subdivisions=2, radius=rng.uniform(0.15, 0.25) * radius)
            bump.apply_translation(points[index])
            extra.append(bump)
    return extra


def _flattened(carrier: trimesh.Trimesh, points, centre: np.ndarray, radius: float, rng: np.random.Generator) -> trimesh.Trimesh:
    """The carrier with the region's top pressed onto a plane, fading out before the region's border."""
    low, high = points[:, 1].min(), points[:, 1].max()
    plane = high - rng.uniform(0.3, 0.5) * (high - low)
    distance = np.linalg.norm(carrier.vertices - centre, axis=1) / radius
    weight = np.clip((1.0 - distance) / (1.0 - INNER), 0.0, 1.0)
    weight = weight * weight * (3.0 - 2.0 * weight)
    vertices = carrier.vertices.copy()
    vertices[:, 1] -= weight * np.maximum(vertices[:, 1] - plane, 0.0)
    return trimesh.Trimesh(vertices, carrier.faces, process=False)


def _region_part(carrier: trimesh.Trimesh, inside: np.ndarray, centre: np.ndarray, radius: float, part: str,
                 rng: np.random.Generator) -> tuple[trimesh.Trimesh, list[trimesh.Trimesh]]:
    """(the carrier, reshaped where the part changes it, and the part's extra pieces)."""
    points, normals = carrier.vertices[inside], carrier.vertex_normals[inside]
    inner = np.linalg.norm(points - centre, axis=1) < INNER * radius
    if part == "horn":
        return carrier, _horn(points, normals, inner, radius, rng)
    if part == "ears":
        return carrier, _ears(points, normals, inner, radius, rng)
    if part in ("spiky", "bumpy"):
        return carrier, _scattered(part, points, normals, inner, radius, rng)
    if part == "flat_top":
        return _flattened(carrier, points, centre, radius, rng), []
    raise ValueError(part)


def random_region_scene(rng: np.random.Generator) -> tuple[trimesh.Trimesh, trimesh.Trimesh, np.ndarray, str | None]:
    """(the scene, the piece carrying the region as it was before the part, (V,) bool: that
    piece's vertices in the region, the part or None), turned about Y at random. An edit frames
    the selection of its input, so the frame comes from the piece before the part. The scene's
    size is arbitrary: a region-framed edit normalises the region."""
    pieces, carrier, radius_range, direction = _host(rng)
    centre, _ = shapes.surface_point(carrier, direction)
    reach = float(np.linalg.norm(carrier.vertices - carrier.vertices.mean(axis=0), axis=1).max())
    radius = rng.uniform(*radius_range) * reach
    inside = np.linalg.norm(carrier.vertices - centre, axis=1) < radius
    part = None if rng.random() < PLAIN_FRACTION else str(rng.choice(REGION_PARTS))
    shaped, extra = (carrier, []) if part is None else _region_part(carrier, inside, centre, radius, part, rng)
    scene = trimesh.util.concatenate([shaped, *extra, *[piece for piece in pieces if piece is not carrier]])
    turn = trimesh.transformations.rotation_matrix(rng.uniform(0, 2 * np.pi), [0.0, 1.0, 0.0])
    before = carrier.copy()
    for mesh in (scene, before):
        mesh.apply_transform(turn)
    return scene, before, inside, part


def caption(part: str | None, rng: np.random.Generator) -> str:
    """A region scene's caption: a short form of its part ("a horn on top", "spiky"), or the
    empty prompt for an untouched region."""
    return "" if part is None else str(rng.choice(shapes.PART_PHRASES[part][1]))
