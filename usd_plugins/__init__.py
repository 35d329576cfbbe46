"""USD plug-ins shipped with MagicClay-USD: the codeless MagicClayEditAPI schema and the usdview plug-in."""

from pathlib import Path

SCHEMA_DIR = Path(__file__).resolve().parent / "schema"
