"""The worker pool: runs stream through :func:`drifteval.campaign.runner.run_one`, one run per
worker at a time, so a worker that dies or hangs costs its own run and nothing else.

- Local (``--jobs N > 1``): ``N`` worker processes, spawned (fresh interpreters, never a fork of
  this process, which may have JAX loaded). This process hands each worker one
  :class:`~drifteval.campaign.expand.RunSpec` at a time over a pipe and waits on the pipes and the
  processes together, so it always knows which run is on which worker (a joblib/loky batch only
  says that *some* worker died, and loky then breaks the whole executor):

  - a worker that dies (OOM kill, segfault, ``kill -9``) ends its run as ``worker_died``, with
    the signal or exit code in the message; a new worker takes its place and the other runs go
    on (``--retry-failed`` runs it again);
  - a run past ``run_timeout_s`` of wall time (from its start on the worker) has its worker
    killed and ends as ``timeout``; a new worker takes its place.

  Each worker pins itself to a free core on its first run (:func:`runner.pin_to_free_core`),
  dies with this process (``PR_SET_PDEATHSIG``), ignores Ctrl-C (this process stops it), keeps
  its compiled functions for every later run, and gets the controllers registered in this
  process (:data:`drifteval.control.registry.CONTROLLERS`, e.g. a plugin added at run time).
- ``--jobs 1`` runs in this process, pinned to one core for the duration like a worker; the time
  limit is a ``SIGALRM`` there, which interrupts Python code but not a call stuck in C.
- A Dask cluster (the caller made joblib's ``dask`` backend active with ``parallel_config``,
  :mod:`drifteval.campaign.dask_backend`): every run is submitted at once as its own future
  through the backend's ``distributed.Client``; the scheduler retries a run whose worker died
  (``distributed.scheduler.allowed-failures``), and one that still fails (``KilledWorker``) ends
  as ``worker_died``, as on the local pool. The time limit is not enforced there (a task's
  thread cannot be stopped). Any other joblib backend runs through ``joblib.Parallel`` as is.
- A run id that arrives twice is handed on once.
- Ctrl-C (or SIGTERM): the results that arrived are already stored; the workers are stopped;
  :func:`run_pool` returns with ``interrupted = True``.
- Progress: a rich progress bar (done, failed, running, ETA) when stderr is a terminal, else a
  log line every ``log_every`` runs or ``log_seconds`` seconds, and one per failed run.
"""

from __future__ import annotations

import os
import signal
import socket
import sys
import time
from dataclasses import dataclass
from datetime import datetime, timezone
from typing import Any, Callable, Iterable, Iterator, TextIO

from drifteval.campaign.expand import RunSpec
from drifteval.campaign.runner import RunResult, config_columns, pin_to_free_core, release_core
from drifteval.campaign.runner import run_one
from drifteval.campaign.store import TIMEOUT, WORKER_DIED

# A worker that has not said it started its run this long after it was handed over is treated
# as hung (a spawned interpreter imports drifteval and JAX in a few seconds).
WORKER_START_ALLOWANCE_S = 120.0
# A worker that dies before it starts a run (e.g. at import) gets the run again this many times.
MAX_START_FAILURES = 2


@dataclass
class PoolOutcome:
    n_done: int  # results received and handed to on_result
    n_failed: int  # of which status != "ok"
    interrupted: bool
    elapsed_s: float


class RunTimeout(BaseException):
    """Raised by the ``SIGALRM`` of an in-process run past its limit (a BaseException, so the
    run's own ``except Exception`` does not turn it into an ``error`` row)."""


def default_jobs() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def run_pool(
    specs: Iterable[RunSpec],
    *,
    jobs: int,
    on_result: Callable[[RunResult, RunSpec], None],
    progress: Progress | None = None,
    total: int | None = None,
    run_timeout_s: float | None = None,
) -> PoolOutcome:
    """Run ``specs`` (any iterable; consumed as workers free up) on ``jobs`` workers;
    ``on_result(result, spec)`` gets each result as it arrives, in this process (the only
    writer); an exception from it stops the pool and propagates. ``total``: the number of specs
    (for the progress; default ``len(specs)``). ``run_timeout_s``: the wall-clock limit of one
    run (None: none)."""
    if total is None:
        specs = list(specs)
        total = len(specs)
    progress = progress or Progress.for_stream(sys.stderr)
    t0 = time.perf_counter()
    counts = {"done": 0, "failed": 0}
    seen: set[str] = set()

    def deliver(result: RunResult, spec: RunSpec, running: int) -> None:
        if result.run_id in seen:  # a retried task whose first result arrived
            return
        seen.add(result.run_id)
        on_result(result, spec)
        counts["done"] += 1
        failed = result.row.get("status") != "ok"
        counts["failed"] += failed
        progress.update(counts["done"], counts["failed"], running, result if failed else None)

    interrupted = False
    previous_term = _raise_on_sigterm()
    progress.start(total, jobs)
    kind, client = _backend()
    try:
        if kind == "dask":
            _run_dask(client, specs, deliver)
        elif kind == "joblib":
            _run_joblib(specs, jobs, deliver)
        elif jobs == 1:
            _run_here(specs, deliver, run_timeout_s)
        else:
            _LocalPool(jobs, run_timeout_s).run(specs, deliver)
    except KeyboardInterrupt:
        interrupted = True
    finally:
        signal.signal(signal.SIGTERM, previous_term)
        progress.close()
    return PoolOutcome(counts["done"], counts["failed"], interrupted, time.perf_counter() - t0)


def _backend() -> tuple[str, Any]:
    """``local`` (loky or sequential: the joblib default), ``dask`` (with its client) or
    ``joblib`` (another backend chosen with ``joblib.parallel_config``)."""
    from joblib.parallel import get_active_backend

    backend, _ = get_active_backend()
    name = type(backend).__name__
    if name in ("LokyBackend", "SequentialBackend"):
        return "local", None
    if name == "DaskDistributedBackend":
        return "dask", backend.client
    return "joblib", None


def failed_result(spec: RunSpec, status: str, message: str, *, pid: int | None = None,
                  started_at: datetime | None = None,
                  wall_time_s: float | None = None) -> RunResult:  # fmt: skip
    """The row of a run that gave no result of its own (its worker died or was killed)."""
    import drifteval

    row = config_columns(spec)
    row.update(status=status, error=message, message=message, host=socket.gethostname(),
               worker_pid=pid, worker_core=None, worker_core_shared=None,
               started_at=started_at or datetime.now(timezone.utc), wall_time_s=wall_time_s,
               drifteval_version=drifteval.__version__)  # fmt: skip
    return RunResult(run_id=spec.run_id, row=row, trace=None)


def describe_exit(exitcode: int | None) -> str:
    """``killed by signal SIGKILL (9)`` / ``exited with code 3``."""
    if exitcode is None:
        return "vanished"
    if exitcode < 0:
        try:
            name = signal.Signals(-exitcode).name
        except ValueError:
            name = f"signal {-exitcode}"
        hint = " (the kernel's out-of-memory killer, or kill -9)" if -exitcode == 9 else ""
        return f"was killed by {name} ({-exitcode}){hint}"
    return f"exited with code {exitcode}"


# -- in this process -------------------------------------------------------------------------------


def _run_here(specs: Iterable[RunSpec], deliver, run_timeout_s: float | None) -> None:
    """``--jobs 1``: run in this process, pinned to one core for the duration."""
    pin_to_free_core()
    use_alarm = run_timeout_s is not None and _can_alarm()
    previous = signal.signal(signal.SIGALRM, _raise_timeout) if use_alarm else None
    try:
        for spec in specs:
            started_at, t0 = datetime.now(timezone.utc), time.perf_counter()
            try:
                if use_alarm:
                    signal.setitimer(signal.ITIMER_REAL, run_timeout_s)
                try:
                    result = run_one(spec, worker=False)
                finally:
                    if use_alarm:
                        signal.setitimer(signal.ITIMER_REAL, 0)
            except RunTimeout:
                result = failed_result(spec, TIMEOUT, f"no result within the {run_timeout_s:g} s "
                                       f"limit: stopped", pid=os.getpid(), started_at=started_at,
                                       wall_time_s=time.perf_counter() - t0)  # fmt: skip
            deliver(result, spec, 1)
    finally:
        if use_alarm:
            signal.signal(signal.SIGALRM, previous)
        release_core()


def _can_alarm() -> bool:
    import threading

    return hasattr(signal, "setitimer") and threading.current_thread() is threading.main_thread()


def _raise_timeout(signum, frame):
    raise RunTimeout


# -- local worker processes ------------------------------------------------------------------------


def _worker_main(conn, controllers: dict[str, str]) -> None:
    """A worker: one run at a time from ``conn``, ``("started", run_id)`` then
    ``("result", RunResult)`` back; exits when the pipe closes or on ``None``."""
    from drifteval.campaign.runner import die_with_parent
    from drifteval.control.registry import CONTROLLERS

    die_with_parent()
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle
    CONTROLLERS.update(controllers)
    while True:
        try:
            spec = conn.recv()
        except (EOFError, OSError):
            return
        if spec is None:
            return
        conn.send(("started", spec.run_id))
        conn.send(("result", run_one(spec, worker=True)))


@dataclass
class _Worker:
    process: Any
    conn: Any
    spec: RunSpec | None = None
    handed_at: float = 0.0  # time.monotonic() when the spec was sent
    started_at: float | None = None  # when the worker said it started it
    started_utc: datetime | None = None


class _LocalPool:
    def __init__(self, jobs: int, run_timeout_s: float | None) -> None:
        import multiprocessing

        self.jobs = jobs
        self.run_timeout_s = run_timeout_s
        self.ctx = multiprocessing.get_context("spawn")
        self.workers: list[_Worker] = []
        self.requeued: list[RunSpec] = []
        self.start_failures: dict[str, int] = {}

    def run(self, specs: Iterable[RunSpec], deliver) -> None:
        from multiprocessing.connection import wait

        source: Iterator[RunSpec] = iter(specs)
        try:
            while True:
                self._dispatch(source)
                busy = [w for w in self.workers if w.spec is not None]
                if not busy:
                    return
                handles = [w.conn for w in busy] + [w.process.sentinel for w in busy]
                ready = set(wait(handles, timeout=self._wait_s(busy)))
                for w in busy:
                    if w.conn in ready or w.process.sentinel in ready:
                        self._service(w, deliver)
                self._enforce_limits(deliver)
        finally:
            self._stop()

    def _spawn(self) -> _Worker:
        from drifteval.control.registry import CONTROLLERS

        parent, child = self.ctx.Pipe()
        process = self.ctx.Process(target=_worker_main, args=(child, dict(CONTROLLERS)),
                                   name="drifteval-worker", daemon=True)  # fmt: skip
        process.start()
        child.close()
        worker = _Worker(process, parent)
        self.workers.append(worker)
        return worker

    def _dispatch(self, source: Iterator[RunSpec]) -> None:
        while True:
            idle = [w for w in self.workers if w.spec is None]
            if not idle and len(self.workers) >= self.jobs:
                return
            spec = self.requeued.pop(0) if self.requeued else next(source, None)
            if spec is None:
                return
            worker = idle[0] if idle else self._spawn()
            try:
                worker.conn.send(spec)
            except OSError:  # it died idle: the run never reached it
                self._retire(worker)
                self.requeued.insert(0, spec)
                continue
            worker.spec, worker.handed_at = spec, time.monotonic()
            worker.started_at = worker.started_utc = None

    def _service(self, w: _Worker, deliver) -> None:
        try:
            while w.conn.poll():
                kind, payload = w.conn.recv()
                if kind == "started":
                    w.started_at, w.started_utc = time.monotonic(), datetime.now(timezone.utc)
                elif kind == "result":
                    spec, w.spec = w.spec, None
                    deliver(payload, spec, self._running())
                    return  # if it died right after, the next hand-over finds out
        except (EOFError, OSError):
            pass
        else:
            if w.process.is_alive():
                return
        # the worker is gone with its run
        w.process.join(timeout=5)
        spec, exitcode, pid = w.spec, w.process.exitcode, w.process.pid
        self._retire(w)
        if spec is None:
            return
        if w.started_at is None and self.start_failures.get(spec.run_id, 0) < MAX_START_FAILURES:
            self.start_failures[spec.run_id] = self.start_failures.get(spec.run_id, 0) + 1
            self.requeued.insert(0, spec)  # it died before the run began
            return
        wall = time.monotonic() - (w.started_at or w.handed_at)
        message = f"the worker process (pid {pid}) {describe_exit(exitcode)} during the run"
        deliver(failed_result(spec, WORKER_DIED, message, pid=pid, started_at=w.started_utc,
                              wall_time_s=wall), spec, self._running())  # fmt: skip

    def _enforce_limits(self, deliver) -> None:
        now = time.monotonic()
        for w in [w for w in self.workers if w.spec is not None]:
            over = self._deadline(w) is not None and now > self._deadline(w)
            if not over:
                continue
            spec, pid = w.spec, w.process.pid
            w.process.kill()
            w.process.join(timeout=10)
            self._retire(w)
            if w.started_at is None:
                message = (f"the worker process (pid {pid}) did not start the run within "
                           f"{WORKER_START_ALLOWANCE_S:g} s: killed")  # fmt: skip
            else:
                message = (f"no result within the {self.run_timeout_s:g} s limit: its worker "
                           f"process (pid {pid}) was killed")  # fmt: skip
            wall = now - (w.started_at or w.handed_at)
            deliver(failed_result(spec, TIMEOUT, message, pid=pid, started_at=w.started_utc,
                                  wall_time_s=wall), spec, self._running())  # fmt: skip

    def _deadline(self, w: _Worker) -> float | None:
        if w.started_at is None:
            return w.handed_at + WORKER_START_ALLOWANCE_S + (self.run_timeout_s or 0.0)
        return None if self.run_timeout_s is None else w.started_at + self.run_timeout_s

    def _wait_s(self, busy: list[_Worker]) -> float:
        deadlines = [d for d in (self._deadline(w) for w in busy) if d is not None]
        if not deadlines:
            return 5.0
        return min(5.0, max(0.01, min(deadlines) - time.monotonic() + 0.01))

    def _running(self) -> int:
        return sum(w.spec is not None for w in self.workers)

    def _retire(self, w: _Worker) -> None:
        try:
            w.conn.close()
        except OSError:
            pass
        if w in self.workers:
            self.workers.remove(w)

    def _stop(self) -> None:
        """Idle workers are told to exit; busy ones (an interruption) are killed."""
        for w in list(self.workers):
            if w.spec is None:
                try:
                    w.conn.send(None)
                except OSError:
                    pass
            else:
                w.process.kill()
        for w in list(self.workers):
            w.process.join(timeout=10)
            if w.process.is_alive():
                w.process.kill()
                w.process.join(timeout=5)
            self._retire(w)


# -- Dask and other joblib backends ----------------------------------------------------------------


def _registered() -> dict[str, str]:
    from drifteval.control.registry import CONTROLLERS

    return dict(CONTROLLERS)


def run_on_dask_worker(spec: RunSpec, controllers: dict[str, str]) -> RunResult:
    """The task a Dask worker runs: :func:`run_one` with this process's controllers."""
    from drifteval.control.registry import CONTROLLERS

    CONTROLLERS.update(controllers)
    return run_one(spec, worker=False)


def _run_dask(client, specs: Iterable[RunSpec], deliver) -> None:
    """Every run at once, as its own future: the scheduler hands them to workers as they free up
    or join; a future that failed because its workers died becomes a ``worker_died`` row."""
    from distributed import KilledWorker, as_completed

    controllers = _registered()
    by_key: dict[str, RunSpec] = {}
    futures = []
    for spec in specs:
        future = client.submit(run_on_dask_worker, spec, controllers, pure=False,
                               key=f"drifteval-run-{spec.run_id}-{os.urandom(4).hex()}")
        by_key[future.key] = spec
        futures.append(future)
    running = len(futures)
    # the backend's client is not the process default (dask_backend opens it with
    # set_as_default=False, so a user's own client is left alone): make it current here
    with client.as_current():
        try:
            for future in as_completed(futures):
                spec = by_key.pop(future.key)
                running -= 1
                if future.status == "finished":
                    result = future.result()
                else:
                    err = future.exception()
                    if not isinstance(err, KilledWorker):
                        raise err
                    result = failed_result(spec, WORKER_DIED, "the Dask workers running it died "
                                           f"(KilledWorker: {' '.join(str(err).split())})")
                future.release()
                deliver(result, spec, min(running, len(client.ncores()) or 1))
        finally:
            for future in futures:
                if future.key in by_key:
                    future.cancel()


def _run_joblib(specs: Iterable[RunSpec], jobs: int, deliver) -> None:
    """A joblib backend other than loky and dask: one ``Parallel`` over the runs."""
    from joblib import Parallel, delayed

    specs = list(specs)
    by_id = {s.run_id: s for s in specs}
    parallel = Parallel(n_jobs=jobs, return_as="generator_unordered", batch_size=1)
    results = parallel(delayed(run_on_dask_worker)(s, _registered()) for s in specs)
    try:
        for result in results:
            deliver(result, by_id[result.run_id], jobs)
    finally:
        results.close()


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
