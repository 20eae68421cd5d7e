"""The worker pool: runs stream through :func:`drifteval.campaign.runner.run_one` under joblib.

- ``joblib.Parallel(n_jobs, backend="loky", return_as="generator_unordered", batch_size=1)``:
  loky spawns fresh interpreters (never a fork of this process, which may have JAX loaded), and
  results come back as they finish. Any joblib backend set by the caller with
  ``joblib.parallel_config`` (e.g. ``dask``, :mod:`drifteval.campaign.dask_backend`) is used
  instead of loky, with no code change; its workers are not pinned here. A run id that arrives
  twice (a task retried after a worker died) is handed on once.
- ``n_jobs = 1`` runs in this process (joblib's sequential backend), pinned to one core for the
  duration like a worker.
- Each worker pins itself to a free core on its first run (:func:`runner.pin_to_free_core`), dies
  with this process, and keeps its compiled functions (module-level jits, the MPC's per-process
  OCP cache, JAX's persistent compilation cache) for every later run. Idle workers exit after
  ``IDLE_WORKER_TIMEOUT_S``.
- Ctrl-C (or SIGTERM): the results that arrived are already stored; joblib stops the workers;
  :func:`run_pool` returns with ``interrupted = True``.
- Progress: a rich progress bar (done, failed, running, ETA) when stderr is a terminal, else a
  log line every ``log_every`` runs or ``log_seconds`` seconds, and one per failed run.
"""

from __future__ import annotations

import signal
import sys
import time
from dataclasses import dataclass
from typing import Callable, Iterable, TextIO

from drifteval.campaign.expand import RunSpec
from drifteval.campaign.runner import RunResult, pin_to_free_core, release_core, run_one

IDLE_WORKER_TIMEOUT_S = 60.0


@dataclass
class PoolOutcome:
    n_done: int  # results received and handed to on_result
    n_failed: int  # of which status != "ok"
    interrupted: bool
    elapsed_s: float


def default_jobs() -> int:
    import os

    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def run_pool(
    specs: Iterable[RunSpec],
    *,
    jobs: int,
    on_result: Callable[[RunResult], None],
    progress: Progress | None = None,
) -> PoolOutcome:
    """Run ``specs`` on ``jobs`` workers; ``on_result`` gets each result as it arrives (in this
    process: the only writer)."""
    import contextlib

    from joblib import Parallel, delayed, parallel_config

    specs = list(specs)
    progress = progress or Progress.for_stream(sys.stderr)
    t0 = time.perf_counter()
    n_done = n_failed = 0
    interrupted = False
    previous_term = _raise_on_sigterm()
    progress.start(len(specs), jobs)
    local = _default_backend()
    # Only this pool's own processes are pinned here; a cluster's workers set themselves up
    # (drifteval.campaign.dask_backend.WorkerSetup).
    worker = jobs > 1 and local
    in_parent = jobs == 1 and local
    config = (parallel_config(backend="loky", idle_worker_timeout=IDLE_WORKER_TIMEOUT_S)
              if local else contextlib.nullcontext())  # fmt: skip
    seen: set[str] = set()
    try:
        if in_parent:
            pin_to_free_core()
        with config:
            # A cluster gets every run at once: its scheduler hands them to workers as they free
            # up or join (joblib fixes its in-flight count from the workers present at start).
            parallel = Parallel(n_jobs=jobs, return_as="generator_unordered", batch_size=1,
                                pre_dispatch="2 * n_jobs" if local else "all")  # fmt: skip
            results = parallel(delayed(run_one)(spec, worker=worker) for spec in specs)
            try:
                for result in results:
                    if result.run_id in seen:  # a retried task whose first result arrived
                        continue
                    seen.add(result.run_id)
                    on_result(result)
                    n_done += 1
                    failed = result.row.get("status") != "ok"
                    n_failed += failed
                    progress.update(n_done, n_failed, min(jobs, len(specs) - n_done),
                                    result if failed else None)  # fmt: skip
            finally:
                results.close()  # on an interruption: joblib stops the workers
    except KeyboardInterrupt:
        interrupted = True
    finally:
        if in_parent:
            release_core()  # the sequential backend ran the runs in this process
        signal.signal(signal.SIGTERM, previous_term)
        progress.close()
    return PoolOutcome(n_done, n_failed, interrupted, time.perf_counter() - t0)


def _default_backend() -> bool:
    """True unless the caller chose a backend with ``joblib.parallel_config`` (e.g. dask)."""
    from joblib.parallel import get_active_backend

    backend, _ = get_active_backend()
    return type(backend).__name__ in ("LokyBackend", "SequentialBackend")


def _raise_on_sigterm():
    def handler(signum, frame):
        raise KeyboardInterrupt

    try:
        return signal.signal(signal.SIGTERM, handler)
    except ValueError:  # not the main thread
        return signal.getsignal(signal.SIGTERM)


# -- progress --------------------------------------------------------------------------------------


class Progress:
    """Log lines to ``stream``; :meth:`for_stream` picks a progress bar for a terminal."""

    def __init__(self, stream: TextIO | None = None, log_every: int | None = None,
                 log_seconds: float = 30.0) -> None:  # fmt: skip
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
                       f"{row.get('status')}: {row.get('error')}")  # fmt: skip
        now = time.perf_counter()
        if done == self.total or done % self.every == 0 or now - self.t_last >= self.log_seconds:
            self.t_last = now
            elapsed = now - self.t0
            eta = elapsed / done * (self.total - done) if done else float("nan")
            self._line(f"{done}/{self.total} done, {failed} failed, {running} running, "
                       f"elapsed {_hms(elapsed)}, ETA {_hms(eta)}")  # fmt: skip

    def close(self) -> None:
        pass

    def _line(self, text: str) -> None:
        stamp = time.strftime("%H:%M:%S")
        print(f"[{stamp}] {text}", file=self.stream, flush=True)


class RichProgress(Progress):
    def start(self, total: int, jobs: int) -> None:
        from rich.console import Console
        from rich.progress import (BarColumn, MofNCompleteColumn, Progress as Bar, TextColumn,
                                   TimeElapsedColumn, TimeRemainingColumn)  # fmt: skip

        self.total, self.jobs = total, jobs
        self.console = Console(file=self.stream)
        self.bar = Bar(
            TextColumn("[bold]runs"), BarColumn(), MofNCompleteColumn(),
            TextColumn("[red]{task.fields[failed]} failed"),
            TextColumn("{task.fields[running]} running"),
            TimeElapsedColumn(), TextColumn("ETA"), TimeRemainingColumn(),
            console=self.console, speed_estimate_period=600.0,
        )  # fmt: skip
        self.bar.start()
        self.task = self.bar.add_task("runs", total=total, failed=0, running=min(jobs, total))

    def update(self, done: int, failed: int, running: int, failure: RunResult | None) -> None:
        if failure is not None:
            row = failure.row
            self.console.print(f"run {failure.run_id} ({row.get('controller')}, "
                               f"{row.get('v_ref_mps'):g} m/s, ice set {row.get('ice_set')}) "
                               f"{row.get('status')}: {row.get('error')}",
                               highlight=False, markup=False)  # fmt: skip
        self.bar.update(self.task, completed=done, failed=failed, running=running)

    def close(self) -> None:
        self.bar.stop()


def _hms(seconds: float) -> str:
    if seconds != seconds:  # NaN
        return "?"
    seconds = int(round(seconds))
    return f"{seconds // 3600}:{seconds // 60 % 60:02d}:{seconds % 60:02d}"
