"""MagicClay-USD: sculpt a selected region of a USD mesh with a hybrid mesh + neural SDF.

The library face (docs/api.md; the whole of it is `magicclay.api`): `edit`, `generate`, `EditReport`,
`BakeOptions`, `EditConfig` and `build_config`, with guidance recipes from `magicclay.recipes`.
They load on first use, so `import magicclay` stays light (no torch or pxr) for the CLI's
`--help` and a host's start-up.
"""

__version__ = "0.1.0"

# name -> the module that defines it
_LAZY = {
    "edit": "magicclay.api",
    "generate": "magicclay.api",
    "EditReport": "magicclay.api",
    "BakeOptions": "magicclay.api",
    "EditConfig": "magicclay.hybrid.config",
    "build_config": "magicclay.hybrid.config",
}

# Modules reachable as attributes without their own import (`magicclay.recipes.reference(...)`).
_MODULES = ("api", "guidance", "recipes")

__all__ = ["__version__", *_LAZY, *_MODULES]


def __getattr__(name: str):
    import importlib

    if name in _MODULES:
        return importlib.import_module(f"magicclay.{name}")
    if name not in _LAZY:
        raise AttributeError(f"module 'magicclay' has no attribute {name!r}")
    return getattr(importlib.import_module(_LAZY[name]), name)
