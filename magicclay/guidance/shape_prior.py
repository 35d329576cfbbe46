"""The shape prior that ships in the package: a small text-conditioned diffusion model over
camera-space normal images of procedural shapes, trained here by pipelines/prior/train.py
(docs/shape_prior.md: its vocabulary, data and limits). It is an ordinary diffusers-format
folder (`MagicClayShapePrior`) that the SDS loader reads like any other; it is what `--prompt`
uses when no `--model` is given."""

from __future__ import annotations

import json
from pathlib import Path

from magicclay.errors import InputError

BUNDLED_FOLDER = Path(__file__).resolve().parents[1] / "data" / "shape_prior"
RECORD = "prior.json"


def bundled_prior() -> Path:
    """The bundled prior's folder; InputError when the installation lacks it."""
    if not (BUNDLED_FOLDER / "model_index.json").is_file():
        raise InputError(f"{BUNDLED_FOLDER}: the bundled shape prior is missing from this installation; pass --model DIR")
    return BUNDLED_FOLDER


def _training_record(folder: Path) -> dict:
    """A prior folder's prior.json, {} when it has none (a model that is not a shape prior)."""
    record = Path(folder) / RECORD
    return json.loads(record.read_text()) if record.is_file() else {}


def concepts(folder: Path = BUNDLED_FOLDER) -> list[str]:
    """The concepts a prior folder was trained on (its prior.json), [] when it has no record."""
    return list(_training_record(folder).get("concepts", []))


def trained_framing(folder: Path) -> str | None:
    """The framing (magicclay.hybrid.config.FRAMINGS) a prior folder's training views were
    made with, from its prior.json; None when it records none (or is not a shape prior)."""
    return _training_record(folder).get("framing")


def default_notice(folder: Path = BUNDLED_FOLDER) -> str:
    return f"the bundled shape prior knows {len(concepts(folder))} concepts; pass --model for a Stable Diffusion or IF folder"
