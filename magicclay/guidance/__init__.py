"""magicclay.guidance: what drives the shape — SDS over diffusers models, or reference renders."""

from magicclay.guidance.protocol import Guidance, GuidanceOutput, make_guidance
from magicclay.guidance.reference import ReferenceGuidance
from magicclay.guidance.sds import HIGH_RES, LOW_RES_SDF, SDSConfig, SDSGuidance

__all__ = [
    "HIGH_RES",
    "LOW_RES_SDF",
    "Guidance",
    "GuidanceOutput",
    "ReferenceGuidance",
    "SDSConfig",
    "SDSGuidance",
    "make_guidance",
]
