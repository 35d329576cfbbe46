"""The optimisation frame: the input mesh centred and scaled so every camera of the rig (docs/hyperparameters.md) sees it whole."""

from __future__ import annotations

from dataclasses import dataclass

import torch

# Bounding-sphere radius in the optimisation frame: at the narrowest field of view (40°)
# and the nearest camera (distance 2) the view cone's half-width is 2·tan 20° ≈ 0.73.
NORMALIZED_RADIUS = 0.7


@dataclass(frozen=True)
class Normalization:
    """x_frame = (x_local − centre) · scale."""

    centre: torch.Tensor  # (3,)
    scale: float

    @classmethod
    def fit(cls, points: torch.Tensor, margin: float = 0.0) -> "Normalization":
        """The frame whose normalised radius holds the points' bounding sphere (about their
        box's centre) grown by `margin` of its radius."""
        low, high = points.min(dim=0).values, points.max(dim=0).values
        centre = 0.5 * (low + high)
        radius = (points - centre).norm(dim=1).max().clamp(min=torch.finfo(points.dtype).tiny)
        return cls(centre=centre, scale=float(NORMALIZED_RADIUS / (radius * (1.0 + margin))))

    def to_frame(self, points: torch.Tensor) -> torch.Tensor:
        return (points - self.centre.to(points)) * self.scale

    def to_local(self, points: torch.Tensor) -> torch.Tensor:
        return points / self.scale + self.centre.to(points)
