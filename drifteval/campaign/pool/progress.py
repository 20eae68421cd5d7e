"""A pool's progress, in runs (not tasks): a rich progress bar (done, failed, running, ETA) when
stderr is a terminal, else a log line every ``log_every`` runs or ``log_seconds`` seconds, and
one per failed run."""

from __future__ import annotations

import sys
import time
from typing import TYPE_CHECKING, TextIO

if TYPE_CHECKING:
    from drifteval.campaign.runner import RunResult


class Progress:
    """Log lines to ``stream``; :meth:`for_stream` picks a progress bar for a terminal."""

    def __init__(self, stream: TextIO | None = None, log_every: int | None = None,
                 log_seconds: float = 30.0) -> None:
        self.stream = stream if stream is not None else sys.stderr
        self.log_every = log_every
        self.log_seconds = log_seconds

    @staticmethod
    def for_stream(stream: TextIO) -> Progress:
        isatty = getattr(stream, "isatty", None)
        return RichProgress(stream) if isatty is not None and isatty() else Progress(stream)

    def start(self, total: int, jobs: int) -> None:
        self.total, self.jobs = total, jobs
        self.t0 = self.t_last = time.perf_counter()
        self.every = self.log_every or max(1, total // 20)
        self._line(f"{total} runs on {jobs} worker{'s' if jobs != 1 else ''}")

    def update(self, done: int, failed: int, running: int, failure: RunResult | None) -> None:
        if failure is not None:
            row = failure.row
            self._line(f"run {failure.run_id} ({row.get('controller')}, "
                       f"{row.get('v_ref_mps'):g} m/s, ice set {row.get('ice_set')}) "
                       f"{row.get('status')}: {row.get('error')}")
        now = time.perf_counter()
        if done == self.total or done % self.every == 0 or now - self.t_last >= self.log_seconds:
            self.t_last = now
            elapsed = now - self.t0
            eta = elapsed / done * (self.total - done) if done else float("nan")
            self._line(f"{done}/{self.total} done, {failed} failed, {running} running, "
                       f"elapsed {_hms(elapsed)}, ETA {_hms(eta)}")

    def close(self) -> None:
        pass

    def _line(self, text: str) -> None:
        stamp = time.strftime("%H:%M:%S")
        print(f"[{stamp}] {text}", file=self.stream, flush=True)


class RichProgress(Progress):
    def start(self, total: int, jobs: int) -> None:
        from rich.console import Console
        from rich.progress import (BarColumn, MofNCompleteColumn, Progress as Bar, TextColumn,
                                   TimeElapsedColumn, TimeRemainingColumn)

        self.total, self.jobs = total, jobs
        self.console = Console(file=self.stream)
        self.bar = Bar(
            TextColumn("[bold]runs"), BarColumn(), MofNCompleteColumn(),
            TextColumn("[red]{task.fields[failed]} failed"),
            TextColumn("{task.fields[running]} running"),
            TimeElapsedColumn(), TextColumn("ETA"), TimeRemainingColumn(),
            console=self.console, speed_estimate_period=600.0,
        )
        self.bar.start()
        self.task = self.bar.add_task("runs", total=total, failed=0, running=min(jobs, total))

    def update(self, done: int, failed: int, running: int, failure: RunResult | None) -> None:
        if failure is not None:
            row = failure.row
            self.console.print(f"run {failure.run_id} ({row.get('controller')}, "
                               f"{row.get('v_ref_mps'):g} m/s, ice set {row.get('ice_set')}) "
                               f"{row.get('status')}: {row.get('error')}",
                               highlight=False, markup=False)
        self.bar.update(self.task, completed=done, failed=failed, running=running)

    def close(self) -> None:
        self.bar.stop()


def _hms(seconds: float) -> str:
    if seconds != seconds:  # NaN
        return "?"
    seconds = int(round(seconds))
    return f"{seconds // 3600}:{seconds // 60 % 60:02d}:{seconds % 60:02d}"
