"""magicclay.guidance: what drives the shape. The backends the hybrid loop talks to (`SDSGuidance`
over diffusers models, `ReferenceGuidance`), which see renders and cameras only; `magicclay.recipes`
builds them for an edit."""

from magicclay.guidance.protocol import Guidance, GuidanceOutput
from magicclay.guidance.score_distillation import PromptEmbeddings, SDSGuidance, embed_prompt, sds_pair
from magicclay.guidance.target_renders import ReferenceGuidance

__all__ = [
    "Guidance",
    "GuidanceOutput",
    "PromptEmbeddings",
    "ReferenceGuidance",
    "SDSGuidance",
    "embed_prompt",
    "sds_pair",
]
