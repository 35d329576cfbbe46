"""Exceptions that map to the documented exit codes of `magicclay-usd`.

0 ok, 1 bug (any other exception), 2 bad input, 3 optimization failed,
4 interrupted (a checkpoint was saved; `--resume` continues).
"""

EXIT_OK = 0
EXIT_BUG = 1
EXIT_BAD_INPUT = 2
EXIT_OPTIMIZATION_FAILED = 3
EXIT_INTERRUPTED = 4


class MagicClayError(Exception):
    """Base of every error the CLI reports as one line."""

    exit_code = EXIT_BUG


class InputError(MagicClayError):
    """The user's file, prim, selection or option is unusable."""

    exit_code = EXIT_BAD_INPUT


class OptimizationError(MagicClayError):
    """The optimization diverged or produced an invalid mesh."""

    exit_code = EXIT_OPTIMIZATION_FAILED


class QualityGateError(OptimizationError):
    """The edit's quality figures leave the configured bounds; nothing was written. `faces`:
    figure -> the input polygons it flags (where the figure names faces)."""

    def __init__(self, message: str, figures: dict, faces: dict | None = None):
        super().__init__(message)
        self.figures = figures
        self.faces = faces or {}


class Interrupted(MagicClayError):
    """The run was cancelled (SIGINT/SIGTERM in the CLI, `cancel()` in the library).
    `checkpoint`: the file a resumed run continues from, or None when there is none (a
    cancelled SDF fit, a run without a checkpoint path)."""

    exit_code = EXIT_INTERRUPTED

    def __init__(self, message: str, checkpoint=None):
        super().__init__(message)
        self.checkpoint = checkpoint
