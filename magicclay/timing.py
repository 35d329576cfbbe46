"""`PhaseClock`: wall seconds of one edit summed per named phase (`report.phase_seconds`).

Host-side times: on CUDA a phase that only queues kernels reads short and the next
synchronising phase pays for it, so the phases of a GPU run sum right but split loosely.
"""

from __future__ import annotations

import time
from contextlib import contextmanager
from typing import Iterator


class PhaseClock:
    """`with clock("name"):` adds the block's seconds to `seconds["name"]`."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}

    @contextmanager
    def __call__(self, name: str) -> Iterator[None]:
        start = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[name] = self.seconds.get(name, 0.0) + time.perf_counter() - start

    def rounded(self, digits: int = 3) -> dict[str, float]:
        return {name: round(value, digits) for name, value in self.seconds.items()}
