"""Procedural training shapes of the bundled shape prior, with their captions.

A shape is a base (ball, blob, box, cylinder, lumpy shape, ring) with at most one part or
treatment (a horn on top, two ears, spikes, bumps, a flat top, a rounded top). Parts are extra
closed meshes overlapping the base: the renderer's depth test shows them as their union, which
is all an image needs. Every shape is Y-up, centred, and random only through the numpy
generator it is given.
"""

from __future__ import annotations

import numpy as np
import trimesh

BASES = ("ball", "blob", "box", "cylinder", "lumpy", "ring")
# What a caption calls each base.
BASE_NOUNS = {"ball": "ball", "blob": "round blob", "box": "box", "cylinder": "cylinder",
              "lumpy": "lumpy shape", "ring": "ring"}
PARTS = ("horn", "ears", "spiky", "bumpy", "flat_top", "rounded_top")
# Each part's phrases: how a full caption attaches it ("a round blob with a horn on top"), and
# the short forms a prompt may use alone ("a horn on top", "spiky").
PART_PHRASES = {
    "horn": ("with a horn on top", ("a horn on top", "horn on top", "a horn")),
    "ears": ("with two ears", ("two ears", "ears")),
    "spiky": ("with spikes", ("spiky", "spikes")),
    "bumpy": ("with bumps", ("bumpy", "bumps")),
    "flat_top": ("with a flat top", ("flat top", "a flat top")),
    "rounded_top": ("with a rounded top", ("rounded top", "a rounded top")),
}
ADJECTIVES = {"spiky": "spiky", "bumpy": "bumpy"}
# Parts a base cannot take: a ring has no top to carry them.
EXCLUDED = {("ring", "horn"), ("ring", "ears"), ("ring", "flat_top"), ("ring", "rounded_top")}
# A "rounded top" is a dome: only bases whose top is not one already show the difference.
DOMED_BASES = ("ball", "blob")
# Probability of a base with no part.
PLAIN_FRACTION = 0.15
SPHERE_SUBDIVISIONS = 3
CYLINDER_SECTIONS = 32
CONE_SECTIONS = 16


def _ellipsoid(rng: np.random.Generator, radii) -> trimesh.Trimesh:
    sphere = trimesh.creation.icosphere(subdivisions=SPHERE_SUBDIVISIONS)
    sphere.apply_scale(radii)
    return sphere


def _blob(rng: np.random.Generator) -> trimesh.Trimesh:
    """A sphere with a few smooth radial swellings (Gaussian bumps in direction space)."""
    sphere = trimesh.creation.icosphere(subdivisions=SPHERE_SUBDIVISIONS)
    directions = sphere.vertices / np.linalg.norm(sphere.vertices, axis=1, keepdims=True)
    radius = np.ones(len(directions))
    for _ in range(rng.integers(3, 6)):
        centre = rng.normal(size=3)
        centre /= np.linalg.norm(centre)
        radius += rng.uniform(-0.12, 0.18) * np.exp(-(1.0 - directions @ centre) / rng.uniform(0.15, 0.4))
    sphere.vertices = directions * radius[:, None]
    return sphere


def base_mesh(kind: str, rng: np.random.Generator) -> trimesh.Trimesh:
    if kind == "ball":
        return _ellipsoid(rng, rng.uniform(0.85, 1.15, 3))
    if kind == "blob":
        return _blob(rng)
    if kind == "box":
        box = trimesh.creation.box(extents=rng.uniform(1.2, 2.0, 3))
        return box.subdivide_to_size(0.25)
    if kind == "cylinder":
        return trimesh.creation.cylinder(radius=rng.uniform(0.6, 0.9), height=rng.uniform(1.0, 1.8),
                                         sections=CYLINDER_SECTIONS, transform=_rotation_x(-np.pi / 2))
    if kind == "lumpy":  # two or three overlapping ellipsoids, the silhouette of a body and a head
        parts = [_ellipsoid(rng, rng.uniform(0.5, 0.9, 3)) for _ in range(rng.integers(2, 4))]
        for part in parts[1:]:
            part.apply_translation(rng.uniform(-0.6, 0.6, 3) * (1.0, 0.5, 1.0))
        return trimesh.util.concatenate(parts)
    if kind == "ring":
        ring = trimesh.creation.torus(major_radius=1.0, minor_radius=rng.uniform(0.25, 0.45),
                                      major_sections=32, minor_sections=16)
        ring.apply_transform(_rotation_x(rng.uniform(-np.pi / 2, np.pi / 2)))
        return ring
    raise ValueError(kind)


def _rotation_x(angle: float) -> np.ndarray:
    return trimesh.transformations.rotation_matrix(angle, [1.0, 0.0, 0.0])


def surface_point(mesh: trimesh.Trimesh, direction: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The vertex furthest along `direction` and its normal: where a part sits on the base."""
    index = int(np.argmax(mesh.vertices @ direction))
    return mesh.vertices[index], mesh.vertex_normals[index]


def cone(base: np.ndarray, axis: np.ndarray, radius: float, height: float, sink: float) -> trimesh.Trimesh:
    """A cone whose base is `sink` below `base` along `axis`, so it meets the surface without a gap."""
    mesh = trimesh.creation.cone(radius=radius, height=height + sink, sections=CONE_SECTIONS)
    axis = axis / np.linalg.norm(axis)
    mesh.apply_transform(trimesh.geometry.align_vectors([0.0, 0.0, 1.0], axis))
    mesh.apply_translation(base - sink * axis)
    return mesh


def tilted_up(rng: np.random.Generator, max_tilt: float) -> np.ndarray:
    tilt, turn = rng.uniform(0.0, max_tilt), rng.uniform(0.0, 2 * np.pi)
    return np.array([np.sin(tilt) * np.cos(turn), np.cos(tilt), np.sin(tilt) * np.sin(turn)])


def _random_directions(rng: np.random.Generator, count: int) -> np.ndarray:
    directions = rng.normal(size=(count, 3))
    return directions / np.linalg.norm(directions, axis=1, keepdims=True)


def _with_part(base: trimesh.Trimesh, part: str, rng: np.random.Generator) -> trimesh.Trimesh:
    size = float(np.linalg.norm(base.extents)) / 2
    if part == "horn":
        point, _ = surface_point(base, tilted_up(rng, 0.3))
        horn = cone(point, tilted_up(rng, 0.35), rng.uniform(0.12, 0.2) * size, rng.uniform(0.5, 0.9) * size, 0.1 * size)
        return trimesh.util.concatenate([base, horn])
    if part == "ears":
        spread = rng.uniform(0.35, 0.6)
        ears = []
        for side in (-1.0, 1.0):
            point, normal = surface_point(base, np.array([side * spread, 1.0, 0.0]) / np.hypot(spread, 1.0))
            axis = normal + np.array([0.0, 1.0, 0.0])
            ears.append(cone(point, axis, rng.uniform(0.12, 0.18) * size, rng.uniform(0.3, 0.45) * size, 0.08 * size))
        return trimesh.util.concatenate([base, *ears])
    if part == "spiky":
        spikes = []
        for direction in _random_directions(rng, int(rng.integers(14, 26))):
            point, normal = surface_point(base, direction)
            spikes.append(cone(point, normal, 0.07 * size, rng.uniform(0.25, 0.4) * size, 0.05 * size))
        return trimesh.util.concatenate([base, *spikes])
    if part == "bumpy":
        bumps = []
        for direction in _random_directions(rng, int(rng.integers(8, 16))):
            point, _ = surface_point(base, direction)
            bump = trimesh.creation.icosphere(subdivisions=2, radius=rng.uniform(0.12, 0.2) * size)
            bump.apply_translation(point)
            bumps.append(bump)
        return trimesh.util.concatenate([base, *bumps])
    if part == "flat_top":  # cut flat: everything above the plane is pressed onto it
        low, high = base.vertices[:, 1].min(), base.vertices[:, 1].max()
        plane = high - rng.uniform(0.25, 0.4) * (high - low)
        vertices = base.vertices.copy()
        vertices[:, 1] = np.minimum(vertices[:, 1], plane)
        return trimesh.Trimesh(vertices, base.faces, process=False)
    if part == "rounded_top":
        return base
    raise ValueError(part)


def _pick(rng: np.random.Generator) -> tuple[str, str | None]:
    if rng.random() < PLAIN_FRACTION:
        return str(rng.choice(BASES)), None
    part = str(rng.choice(PARTS))
    allowed = DOMED_BASES if part == "rounded_top" else [b for b in BASES if (b, part) not in EXCLUDED]
    return str(rng.choice(allowed)), part


def caption(base: str, part: str | None, rng: np.random.Generator) -> str:
    """One of the captions of (base, part): the full form, an adjective form, or the part alone."""
    noun = BASE_NOUNS[base]
    if part is None:
        return f"a {noun}"
    attached, short = PART_PHRASES[part]
    forms = [f"a {noun} {attached}", *short]
    if part in ADJECTIVES:
        forms.append(f"a {ADJECTIVES[part]} {noun}")
    return str(rng.choice(forms))


def vocabulary() -> list[str]:
    """Every word a caption can use, sorted."""
    words = {word for noun in BASE_NOUNS.values() for word in noun.split()} | {"a"}
    for attached, short in PART_PHRASES.values():
        words |= set(attached.split())
        words |= {word for phrase in short for word in phrase.split()}
    words |= set(ADJECTIVES.values())
    return sorted(words)


def random_shape(rng: np.random.Generator) -> tuple[trimesh.Trimesh, str, str | None]:
    """(mesh centred on its bounding sphere with radius 1 and turned about Y at random, base, part)."""
    base, part = _pick(rng)
    mesh = _with_part(base_mesh(base, rng), part, rng) if part is not None else base_mesh(base, rng)
    mesh.apply_transform(trimesh.transformations.rotation_matrix(rng.uniform(0, 2 * np.pi), [0.0, 1.0, 0.0]))
    centre = (mesh.vertices.min(axis=0) + mesh.vertices.max(axis=0)) / 2
    mesh.apply_translation(-centre)
    mesh.apply_scale(1.0 / np.linalg.norm(mesh.vertices, axis=1).max())
    return mesh, base, part
