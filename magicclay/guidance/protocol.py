"""The one interface the hybrid loop talks to, whatever drives the shape.

A guidance turns a batch of differentiable renders into a scalar loss. The loop never
knows whether that loss came from a diffusion model (`sds`) or from target renders
(`reference`); it only backpropagates it and logs `terms`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

from torch import Tensor

from magicclay.errors import InputError

if TYPE_CHECKING:
    from magicclay.render.camera import Cameras

GUIDANCE_KINDS = ("sds", "reference")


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
    "opacity" (C=1, in [0, 1]); backends read only the keys they need. `cameras` holds the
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


def make_guidance(kind: str, **options: Any) -> Guidance:
    """Build a guidance by name.

    "sds": keyword arguments of `SDSGuidance.from_pretrained` (`folder`, `prompt`,
    `config`, `seed`, `device`). "reference": those of `ReferenceGuidance`. An unknown
    kind raises `InputError`.
    """
    if kind == "sds":
        from magicclay.guidance.sds import SDSGuidance

        return SDSGuidance.from_pretrained(**options)
    if kind == "reference":
        from magicclay.guidance.reference import ReferenceGuidance

        return ReferenceGuidance(**options)
    raise InputError(f"unknown guidance {kind!r}; expected one of {', '.join(GUIDANCE_KINDS)}")
