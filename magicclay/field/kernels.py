"""`Kernels`: the passes of the hash-grid encoding as one value, so that the torch passes
(`magicclay.field.hashgrid`) and the native CPU ones (`magicclay.field.native`) are
interchangeable without either module importing the other's."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable


@dataclass(frozen=True)
class Kernels:
    """One implementation of the passes; every device has the torch one.

    forward / backward / double_backward serve `HashGridFunction`; jacobian_forward /
    jacobian_backward serve `HashGridJacobianFunction`.
    """

    name: str
    forward: Callable
    backward: Callable
    double_backward: Callable
    jacobian_forward: Callable
    jacobian_backward: Callable
