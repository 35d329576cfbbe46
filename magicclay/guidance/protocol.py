"""The interface of guidance: `Guidance`, what the hybrid loop talks to (`magicclay.recipes`
builds one from a file or a prompt once the edit is planned).

A guidance turns a batch of differentiable renders into a scalar loss. The loop never
knows whether that loss came from a diffusion model (`sds`) or from target renders
(`reference`); it only backpropagates it and logs `terms`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

from torch import Tensor

if TYPE_CHECKING:
    from magicclay.render.camera import Cameras

# The renders' key of the per-pixel mask an edit passes with them (`Guidance`).
GUIDANCE_MASK = "guidance_mask"


@dataclass
class GuidanceOutput:
    """`loss`: 0-dim tensor (float32 for float32 renders), differentiable w.r.t. the renders.
    `terms`: plain floats for logs and the JSON report (never part of the graph)."""

    loss: Tensor
    terms: dict[str, float] = field(default_factory=dict)


@runtime_checkable
class Guidance(Protocol):
    """What every guidance backend provides.

    `renders` maps a channel name to a (B, H, W, C) float32 tensor with row 0 at the top
    of the image, on the guidance's device: "rgb" (C=3, in [0, 1]), "normal" (C=3),
    "opacity" (C=1, in [0, 1]); backends read only the keys they need. An edit also passes
    "guidance_mask" (C=1, in [0, 1]): 0 where the pixel shows the kept surface, which the edit
    must not move; a backend whose pull is per pixel may confine it to the rest (score
    distillation does). Reference guidance does not: its target agrees with the kept surface
    there, and that pull holds the seam (confined, and the mesh's guidance faded near the border
    besides, the demo's seam ridge at 400 iterations rose from 10.8° to 14.2°, and at 800 it
    folded 0.3% of its edges where it had none). `cameras` holds the
    B views the renders were made from; `step` is the optimisation iteration (schedules
    such as timestep annealing depend on it).
    """

    name: str
    resolution_hint: int  # square render size (pixels) the backend works best at

    def loss(self, renders: dict[str, Tensor], cameras: Cameras, step: int) -> GuidanceOutput: ...

    def describe(self) -> dict[str, Any]:
        """JSON-serialisable settings for the edit report."""
        ...

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue a run bit-identically (random generator state)."""
        ...

    def load_state_dict(self, state: dict[str, Any]) -> None: ...


def distinct_guidances(guidance: Guidance | tuple[Guidance, Guidance] | None) -> list[Guidance]:
    """The objects behind the loop's guidance: none, one, or the (low, high) pair's two (a pair
    may be one object twice)."""
    if guidance is None:
        return []
    if isinstance(guidance, tuple):
        return [guidance[0]] if guidance[0] is guidance[1] else list(guidance)
    return [guidance]
