"""Native CPU kernels of the field, built on first use: the hash grid's (`hashgrid_cpu.cpp`)
and a trilinear read of dense grids (`dense_grid_cpu.cpp`, torch's grid_sample bit for bit).

The C++ sources are compiled with torch's extension builder (ninja and the system C++
compiler) into a folder of torch's extension cache (`TORCH_EXTENSIONS_DIR`, by default
~/.cache/torch_extensions) named after the torch and Python versions and the sources' hash, once
per machine and source version, with a one-line notice on stderr; later processes only load
it. The build reads copies of the sources kept in that folder: torch's builder rebuilds whenever
a source path changes, so two checkouts of one version would otherwise rebuild in turn. Where
they cannot be built the field falls back to torch's kernels with one warning, so a machine
without a compiler is slower, never broken. MAGICCLAY_NATIVE=0 skips the build.
"""

from __future__ import annotations

import functools
import hashlib
import os
import shutil
import sys
import warnings
from pathlib import Path

import torch

from magicclay.atomic import write_bytes
from magicclay.field.kernels import Kernels

SOURCES = tuple(Path(__file__).with_name(name) for name in ("hashgrid_cpu.cpp", "dense_grid_cpu.cpp"))
EXTENSION_NAME = "magicclay_hashgrid"
DENSE_GRID_OPS = "magicclay_dense_grid"
DISABLE_ENV = "MAGICCLAY_NATIVE"
SOURCE_HASH_DIGITS = 12
# OpenMP: at::parallel_for's pragmas are compiled into the extension (torch's own pool is
# OpenMP); without the flag the kernels run on one thread whatever torch.set_num_threads says.
COMPILE_FLAGS = ["-O3", "-fopenmp"]
LINK_FLAGS = ["-fopenmp"]


class NativeUnavailable(RuntimeError):
    """The native kernels were asked for explicitly and cannot be built or loaded."""


def cpu_kernels(required: bool = False):
    """The native `Kernels`, or None (after one warning) when they cannot be had; `required`
    raises `NativeUnavailable` instead."""
    ops, reason = _load()
    if ops is not None:
        return _kernels(ops)
    if required:
        raise NativeUnavailable(f"native hash-grid kernels unavailable: {reason}")
    _warn_once(reason)
    return None


def trilinear_op():
    """The native trilinear read, `(grid (1, C, D, H, W), points (N, 3)) -> (C, N)` as
    `magicclay.field.sdf.read_trilinear` documents it, or None (after the kernels' one warning)
    where they cannot be had."""
    ops, reason = _load()
    if ops is None:
        _warn_once(reason)
        return None
    return getattr(torch.ops, DENSE_GRID_OPS).trilinear


@functools.lru_cache(maxsize=1)
def _load():
    """(ops namespace, None) or (None, reason)."""
    if os.environ.get(DISABLE_ENV, "1") == "0":
        return None, f"{DISABLE_ENV}=0"
    try:
        from torch.utils import cpp_extension

        _put_ninja_on_path()
        folder = build_directory()
        folder.mkdir(parents=True, exist_ok=True)
        copies = [folder / source.name for source in SOURCES]  # the folder is named by their hash
        if not all(copy.exists() for copy in copies):
            sys.stderr.write("magicclay: building the native field kernels (once per machine and version, ~30 s)\n")
            for source, copy in zip(SOURCES, copies):
                write_bytes(copy, source.read_bytes())  # renamed in: a build beside it never reads half a file
        cpp_extension.load(EXTENSION_NAME, [str(copy) for copy in copies], extra_cflags=COMPILE_FLAGS,
                           extra_ldflags=LINK_FLAGS, build_directory=str(folder), is_python_module=False,
                           verbose=False)
    except Exception as exc:  # any build or load failure means: use the torch kernels
        return None, f"{type(exc).__name__}: {str(exc).strip().splitlines()[-1] if str(exc).strip() else ''}"
    return getattr(torch.ops, EXTENSION_NAME), None


def build_directory() -> Path:
    """Where the kernels are built: one folder per torch and Python version and source."""
    root = Path(os.environ.get("TORCH_EXTENSIONS_DIR") or Path.home() / ".cache" / "torch_extensions")
    version = f"torch{torch.__version__}-py{sys.version_info.major}{sys.version_info.minor}"
    source = hashlib.sha256(b"".join(source.read_bytes() for source in SOURCES)).hexdigest()[:SOURCE_HASH_DIGITS]
    return root / f"{EXTENSION_NAME}-{version.replace('+', '_')}-{source}"


def _put_ninja_on_path() -> None:
    """torch's builder runs `ninja` from PATH; the ninja wheel (a dependency) installs it next
    to the interpreter, which is not on PATH when the venv is not activated."""
    if shutil.which("ninja") is None:
        import ninja

        os.environ["PATH"] = ninja.BIN_DIR + os.pathsep + os.environ.get("PATH", "")


@functools.lru_cache(maxsize=1)
def _warn_once(reason: str) -> None:
    warnings.warn(f"hash grid: native CPU kernels unavailable ({reason}); using the slower torch kernels",
                  RuntimeWarning, stacklevel=3)


@functools.lru_cache(maxsize=1)
def _kernels(ops):
    def forward(unit_points, table, layout):
        return ops.forward(unit_points, table, *_layout_args(layout))

    def backward(unit_points, table, grad_out, layout, want_points, want_table):
        grad_points, grad_table = ops.backward(unit_points, table, grad_out, *_layout_args(layout),
                                               want_points, want_table)
        return (grad_points if want_points else None), (grad_table if want_table else None)

    def double_backward(unit_points, table, grad_out, layout, upstream_points, upstream_table, needs):
        empty = table.new_empty(0)
        d_points, d_table, d_grad_out = ops.double_backward(
            unit_points, table, grad_out,
            empty if upstream_points is None else upstream_points,
            empty if upstream_table is None else upstream_table,
            *_layout_args(layout), *needs)
        need_points, need_table, need_grad_out = needs
        return (d_points if need_points else None,
                d_table if need_table and upstream_points is not None else None,
                d_grad_out if need_grad_out else None)

    def jacobian_forward(unit_points, table, layout):
        return ops.jacobian_forward(unit_points, table, *_layout_args(layout))

    def jacobian_backward(unit_points, table, grad_out, grad_jacobian, layout):
        return ops.jacobian_backward(unit_points, table, grad_out, grad_jacobian, *_layout_args(layout))

    return Kernels("native", forward, backward, double_backward, jacobian_forward, jacobian_backward)


def _layout_args(layout) -> tuple:
    return layout.resolution, layout.offset, layout.dense_levels, layout.hash_mask
