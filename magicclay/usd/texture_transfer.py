"""Colours of new faces that stay near the input surface come from the input's own texture.

An edit rarely moves all of its region: around a grown horn most of the selected surface lies
where it was. There the baked tile should show the input's texel detail (eyes, muzzle), not the
appearance field's smoother estimate. Each baked point takes the input texture at its closest
point on the input surface, blended smoothly into the field's colour with the distance:
entirely the input's up to `near`, entirely the field's beyond `far`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial import cKDTree

from magicclay.mesh.geometry import closest_points_on_triangles, closest_triangles
from magicclay.render.mesh_renderer import MeshTexture, texture_colors

# Blend distances in units of the median edge of the input's selected triangles.
NEAR_EDGES = 0.5
FAR_EDGES = 2.0


@dataclass(frozen=True)
class TextureSource:
    """The input's texture on its triangles: corners (T, 3, 3) local positions, uv (T, 3, 2) v up,
    image (H, W, 3) linear, row 0 = top, and the blend distances near < far (local units)."""

    corners: np.ndarray
    uv: np.ndarray
    image: np.ndarray
    near: float
    far: float

    @classmethod
    def of(cls, points: np.ndarray, triangles: np.ndarray, selected: np.ndarray, texture) -> "TextureSource | None":
        """From the input's points (P, 3), triangles (T, 3), selected triangles (T,) bool and
        its `magicclay.usd.shading.FrozenTexture`; None when no triangle is usable."""
        usable = np.asarray(texture.usable, dtype=bool)
        if not usable.any():
            return None
        corners = points[triangles].astype(np.float64)
        region = corners[selected & usable] if (selected & usable).any() else corners[usable]
        edges = np.linalg.norm(region - np.roll(region, 1, axis=1), axis=2)
        median = float(np.median(edges))
        return cls(corners[usable], np.asarray(texture.uv)[usable], np.asarray(texture.image), NEAR_EDGES * median, FAR_EDGES * median)

    def blend(self, color_fn):
        """A colour function: the input texture near the input surface, `color_fn` far from it."""
        tree = cKDTree(self.corners.mean(axis=1))
        corners = torch.from_numpy(self.corners)

        def colors(points: torch.Tensor) -> torch.Tensor:
            field = color_fn(points).float().clamp(0.0, 1.0)
            triangle, distance = (t.numpy() for t in closest_triangles(tree, corners, points.detach().cpu().double()))
            weight = torch.from_numpy(np.clip((self.far - distance) / (self.far - self.near), 0.0, 1.0))
            weight = (weight * weight * (3.0 - 2.0 * weight)).to(field)[:, None]
            near = weight[:, 0] > 0
            kept = torch.zeros_like(field)
            if near.any():
                kept[near] = self.sample(triangle[near.cpu().numpy()], points[near]).to(field)
            return weight * kept + (1.0 - weight) * field

        return colors

    def sample(self, triangle: np.ndarray, points: torch.Tensor) -> torch.Tensor:
        """(N, 3) input texture colours at the closest points of `triangle` (N,) to `points`."""
        corners = torch.from_numpy(self.corners[triangle])
        bary = closest_points_on_triangles(points.detach().cpu().double(), corners)
        texture = MeshTexture(uv=torch.from_numpy(self.uv[triangle]).float(), image=torch.from_numpy(self.image).float(),
                              faces=torch.ones(len(triangle), dtype=torch.bool))
        return texture_colors(texture, torch.arange(len(triangle)), bary[:, :2].float()).to(points.device)
