"""Progress events of a run: what the loop reports, and the stderr printer the CLI uses."""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, TextIO

PRINT_EVERY_SECONDS = 2.0


@dataclass
class IterationEvent:
    iteration: int  # 1-based
    iterations: int
    losses: dict[str, float]
    faces: int
    vertices: int
    phase: str  # FIT_PHASE (the SDF fit: iteration counts fit steps), "warmup" or "guided"
    remeshed: bool = False


FIT_PHASE = "fit"


EventSink = Callable[[IterationEvent], None]


@dataclass
class LossHistory:
    """Every iteration's loss terms, for the report and the loss plot (fit steps are not iterations)."""

    iterations: list[int] = field(default_factory=list)
    terms: dict[str, list[float]] = field(default_factory=dict)
    faces: list[int] = field(default_factory=list)

    def __call__(self, event: IterationEvent) -> None:
        if event.phase == FIT_PHASE:
            return
        self.iterations.append(event.iteration)
        self.faces.append(event.faces)
        for name, value in event.losses.items():
            self.terms.setdefault(name, [float("nan")] * (len(self.iterations) - 1)).append(value)
        for name, values in self.terms.items():
            if len(values) < len(self.iterations):
                values.append(float("nan"))

    def state_dict(self) -> dict:
        return {"iterations": self.iterations, "terms": self.terms, "faces": self.faces}

    def load_state_dict(self, state: dict) -> None:
        self.iterations, self.terms, self.faces = list(state["iterations"]), dict(state["terms"]), list(state["faces"])


class ProgressPrinter:
    """Progress on stderr: on a terminal one updating line per phase (tqdm: phase, iteration,
    ETA, speed, total loss, faces); elsewhere (a farm log, a pipe) a plain line of the same every
    couple of seconds. Every loss term goes to `LossLog` and the report, not here. Speed and ETA
    restart when the run moves from the SDF fit to the iterations."""

    def __init__(self, stream: TextIO | None = None, every_seconds: float = PRINT_EVERY_SECONDS):
        # None: sys.stderr as it is when a line is written (a host or pytest may swap it).
        self.stream, self.every = stream, every_seconds
        self.started = time.monotonic()
        self.first_iteration: int | None = None
        self.fitting: bool | None = None
        self.last_print = 0.0
        self.bar = None

    def __call__(self, event: IterationEvent) -> None:
        now = time.monotonic()
        fitting = event.phase == FIT_PHASE
        stream = self.stream or sys.stderr
        if self.first_iteration is None or fitting != self.fitting:
            self.first_iteration, self.started, self.fitting = event.iteration, now, fitting
        if stream.isatty():
            self._update_bar(event, stream)
            return
        done = event.iteration == event.iterations
        if not done and now - self.last_print < self.every and not event.remeshed:
            return
        self.last_print = now
        elapsed = now - self.started
        steps = event.iteration - self.first_iteration
        rate = steps / elapsed if steps and elapsed > 0 else 0.0
        eta = (event.iterations - event.iteration) / rate if rate > 0 else float("inf")
        stream.write(f"[{event.phase}] iter {event.iteration}/{event.iterations}  {_headline(event)}  faces {event.faces}  "
                     f"{rate:.2f} it/s  ETA {_clock(eta)}\n")
        stream.flush()

    def _update_bar(self, event: IterationEvent, stream: TextIO) -> None:
        from tqdm import tqdm

        if self.bar is None or self.bar.desc != event.phase:
            if self.bar is not None:
                self.bar.close()
            self.bar = tqdm(total=event.iterations, initial=event.iteration - 1, desc=event.phase, file=stream,
                            dynamic_ncols=True, unit="it", mininterval=0.5)
        self.bar.set_postfix_str(f"{_headline(event)}  faces {event.faces}", refresh=False)
        self.bar.update(event.iteration - self.bar.n)
        if event.iteration == event.iterations:
            self.bar.close()
            self.bar = None


class LossLog:
    """Every event as one JSON line (phase, iteration, iterations, faces, vertices, every loss
    term, the Unix time it was logged) appended to a file: `edit --log FILE`, for a farm's log collector or a later plot."""

    def __init__(self, path: Path):
        self.path = path

    def __call__(self, event: IterationEvent) -> None:
        with self.path.open("a") as log:
            log.write(json.dumps({"phase": event.phase, "iteration": event.iteration, "iterations": event.iterations,
                                  "faces": event.faces, "vertices": event.vertices, "losses": event.losses,
                                  "time": round(time.time(), 4)}) + "\n")


def _headline(event: IterationEvent) -> str:
    """The one loss a progress line shows: the total, or the fit's own term."""
    name = "total" if "total" in event.losses else next(iter(event.losses), None)
    return f"{name} {event.losses[name]:.4g}" if name is not None else ""


def _clock(seconds: float) -> str:
    if seconds == float("inf"):
        return "?"
    seconds = int(round(seconds))
    return f"{seconds // 3600}:{seconds // 60 % 60:02d}:{seconds % 60:02d}"
