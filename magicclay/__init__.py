"""MagicClay-USD: sculpt a selected region of a USD mesh with a hybrid mesh + neural SDF."""

__version__ = "0.1.0"
