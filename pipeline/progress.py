"""Progress of a stage's long loop (episodes, steps, frames): count, rate and time left.

On a terminal a rich bar; anywhere else (``dvc repro``'s log, a Prefect task, CI) one plain line
at most every ``every_s`` seconds and one at the end, because a redrawn bar there is either
invisible (rich turns it off) or a wall of carriage returns.
"""

from __future__ import annotations

import sys
import time
from typing import IO, Optional


def _duration(s: float) -> str:
    s = int(round(s))
    return f"{s // 3600}h{s % 3600 // 60:02d}m" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"


class Reporter:
    """``with Reporter("eval libero@lada", total=80, unit="episodes") as r: ... r.advance()``.

    ``total=None`` (not known in advance) reports the count and rate only."""

    def __init__(self, label: str, total: Optional[int] = None, unit: str = "items", every_s: float = 15.0,
                 stream: Optional[IO[str]] = None, tty: Optional[bool] = None) -> None:
        self.label, self.total, self.unit, self.every_s = label, total, unit, every_s
        self.stream = stream or sys.stderr
        self.tty = self.stream.isatty() if tty is None else tty
        self.done = 0
        self._t0 = self._last = 0.0
        self._bar = None
        self._task = None

    def __enter__(self) -> "Reporter":
        self._t0 = self._last = time.monotonic()
        if self.tty:
            from rich.console import Console
            from rich.progress import (BarColumn, MofNCompleteColumn, Progress, TaskProgressColumn, TextColumn,
                                       TimeElapsedColumn, TimeRemainingColumn)
            self._bar = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                                 TaskProgressColumn(), TextColumn("{task.fields[rate]}"), TimeElapsedColumn(),
                                 TimeRemainingColumn(), console=Console(file=self.stream))
            self._bar.start()
            self._task = self._bar.add_task(self.label, total=self.total, rate="")
        return self

    def advance(self, n: int = 1) -> None:
        self.done += n
        now = time.monotonic()
        if self._bar is not None:
            self._bar.update(self._task, advance=n, rate=f"{self.rate():.2f} {self.unit}/s")
        elif now - self._last >= self.every_s:
            self._last = now
            self._line()

    def rate(self) -> float:
        dt = time.monotonic() - self._t0
        return self.done / dt if dt > 0 else 0.0

    def line(self) -> str:
        """``eval libero@lada: 12/80 episodes (15%), 0.21 episodes/s, 1m03s elapsed, ~5m24s left``."""
        elapsed = time.monotonic() - self._t0
        r = self.rate()
        if self.total:
            left = f", ~{_duration((self.total - self.done) / r)} left" if r > 0 and self.done < self.total else ""
            return (f"{self.label}: {self.done}/{self.total} {self.unit} ({100 * self.done / self.total:.0f}%), "
                    f"{r:.2f} {self.unit}/s, {_duration(elapsed)} elapsed{left}")
        return f"{self.label}: {self.done} {self.unit}, {r:.2f} {self.unit}/s, {_duration(elapsed)} elapsed"

    def _line(self) -> None:
        print(self.line(), file=self.stream, flush=True)

    def __exit__(self, *exc: object) -> None:
        if self._bar is not None:
            self._bar.stop()
        else:
            self._line()
