"""Progress of long steps (demonstration collection, lerobot-train, rollout batches) as a person reads it.

Library functions take an `on_progress(what, done, total)` callback and never print. Callers choose the display:
`Milestones` turns the updates into one line per tenth of the work with counts and the time left (Prefect task
logs, log files, pipes); the CLI draws a rich bar on a terminal (flows/cli/common.py).
"""

from __future__ import annotations

import time
from collections.abc import Callable

OnProgress = Callable[[str, int, int], None]  # (what is counted, done, total)


def format_seconds(seconds: float) -> str:
    seconds = max(0, round(seconds))
    hours, rest = divmod(seconds, 3600)
    return f"{hours}:{rest // 60:02d}:{rest % 60:02d}" if hours else f"{rest // 60}:{rest % 60:02d}"


class Milestones:
    """An OnProgress that emits "<what>: <done>/<total> (<p>%), <m:ss> left" each time another 1/parts of a
    count is done (and at its end), so a 9,000-step training logs ten lines, not 9,000."""

    def __init__(self, emit: Callable[[str], None], parts: int = 10, clock: Callable[[], float] = time.monotonic):
        self.emit, self.parts, self.clock = emit, parts, clock
        self._started: dict[str, tuple[float, int]] = {}  # what -> (time, done) when it was first seen
        self._shown: dict[str, int] = {}  # what -> last milestone emitted

    def __call__(self, what: str, done: int, total: int) -> None:
        if total <= 0:
            return
        now = self.clock()
        start, first = self._started.setdefault(what, (now, done))
        milestone = min(self.parts, done * self.parts // total)
        if milestone <= self._shown.get(what, 0) and done < total:
            return
        if done >= total and self._shown.get(what) == self.parts:
            return
        self._shown[what] = milestone
        line = f"{what}: {done}/{total} ({100 * done // total}%)"
        rate = (done - first) / (now - start) if now > start and done > first else 0.0
        if done < total and rate > 0:
            line += f", {format_seconds((total - done) / rate)} left"
        elif done >= total:
            line += f", done in {format_seconds(now - start)}"
        self.emit(line)
