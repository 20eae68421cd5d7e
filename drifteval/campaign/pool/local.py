"""``--jobs N > 1``: ``N`` worker processes on this machine (:class:`LocalPool`), spawned (fresh
interpreters, never a fork of this process, which may have JAX loaded). This process hands each
worker one task (a list of :class:`~drifteval.campaign.expand.RunSpec`) at a time over a pipe and
waits on the pipes and the processes together, so it always knows which runs are on which worker
(a joblib/loky batch only says that *some* worker died, and loky then breaks the whole executor):

- a worker that dies (OOM kill, segfault, ``kill -9``) ends its task's runs as ``worker_died``,
  with the signal or exit code in the message; a new worker takes its place and the other runs go
  on (``--retry-failed`` runs them again);
- a task past its limit of wall time (from its start on the worker) has its worker killed and its
  runs end as ``timeout``; a new worker takes its place.

Each worker pins itself to a free core on its first run (:func:`runner.pin_to_free_core`), dies
with this process (``PR_SET_PDEATHSIG``), ignores Ctrl-C (this process stops it), keeps its
compiled functions for every later run, and gets the controllers registered in this process
(:func:`drifteval.control.registry.registered`, e.g. a plugin registered at run time). Workers
can be started before the pool that uses them (:func:`start_early`), so that they import while this
process reads the folder and expands the spec; such a worker gets the controllers in a
``("controllers", mapping)`` message before its first task. Within :func:`keep_workers` (the
rounds of an adaptive campaign, one pool each), a pool that ends without an interruption leaves
its idle workers to the next pool, with their compiled programs and pinned cores.
"""

from __future__ import annotations

import signal
import time
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import datetime, timezone
from typing import Any, Iterable

from drifteval.campaign.expand import RunSpec
from drifteval.campaign.pool.signals import StopRequest
from drifteval.campaign.pool.tasks import Deliver, Tasks, failed_result, limit_text, task_limit
from drifteval.campaign.runner import run_task
from drifteval.campaign.store import TIMEOUT, WORKER_DIED

# A worker that has not said it started its run this long after it was handed over is treated
# as hung (a spawned interpreter imports drifteval and JAX in a few seconds).
WORKER_START_ALLOWANCE_S = 120.0
# A worker that dies before it starts a task (e.g. at import) gets the task again this many times.
MAX_START_FAILURES = 2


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


def _worker_main(conn, controllers: dict[str, str]) -> None:
    """A worker: one task (a list of runs) at a time from ``conn``, ``("started", run ids)``
    then ``("result", [RunResult, ...])`` back; exits when the pipe closes or on ``None``."""
    from drifteval.campaign.runner import die_with_parent
    from drifteval.control.registry import adopt

    die_with_parent()
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle
    adopt(controllers)
    warm_up()
    while True:
        try:
            task = conn.recv()
        except (EOFError, OSError):
            return
        if task is None:
            return
        if isinstance(task, tuple) and task[0] == "controllers":  # a worker started early
            adopt(task[1])
            continue
        conn.send(("started", [spec.run_id for spec in task]))
        conn.send(("result", run_task(task, worker=True)))


def warm_up() -> None:
    """What every worker needs before its first run, done while it waits for it: the simulator
    and the built-in controllers imported (JAX configured with them)."""
    import drifteval.campaign.runner
    import drifteval.control.esc
    import drifteval.control.mpc.controller  # noqa: F401


# Workers started before the pool that uses them (:func:`start_early`): they import while the
# parent reads the folder and expands the spec.
_EARLY: list[_Worker] = []


# Workers a pool left for the next one (:func:`keep_workers`): they have run tasks, so they
# hold a core each and have their compiled programs.
_KEPT: list[_Worker] = []
_KEEPING = [0]  # how many keep_workers() blocks are open


def start_early(jobs: int) -> None:
    """Start workers now, up to ``jobs`` with those kept or started before, for the next local
    pool of this process; :func:`discard_prestarted` ends those no pool took."""
    if _EARLY:
        return
    import multiprocessing

    ctx = multiprocessing.get_context("spawn")
    for _ in range(jobs - len(_KEPT)):
        _EARLY.append(_start_worker(ctx, {}))


@contextmanager
def keep_workers():
    """Within this block, a local pool that ends without an interruption leaves its idle
    workers to the next pool of this process instead of ending them: an adaptive campaign's
    rounds, one launch each, so pay for starting and loading a worker once. On leaving the
    block the kept workers are told to exit."""
    _KEEPING[0] += 1
    try:
        yield
    finally:
        _KEEPING[0] -= 1
        if not _KEEPING[0]:
            _end_kept()


def _end_kept() -> None:
    """Ask every kept worker to exit, then wait for them together (each takes about a second
    to shut its JAX down)."""
    for w in _KEPT:
        try:
            w.conn.send(None)
        except OSError:
            pass
    while _KEPT:
        _end(_KEPT.pop(), ask_first=True)


def discard_prestarted() -> None:
    """End the early workers no pool took. They never had a task, so they hold nothing (no
    core claim, no file): killed at once rather than waited for through their imports."""
    while _EARLY:
        _end(_EARLY.pop(), ask_first=False)


def _end(w: _Worker, ask_first: bool) -> None:
    """End an idle worker: given 10 s to exit once asked (``ask_first``), else killed."""
    if ask_first:
        w.process.join(timeout=10)
    if w.process.is_alive():
        w.process.kill()
        w.process.join(timeout=5)
    try:
        w.conn.close()
    except OSError:
        pass


def _start_worker(ctx, controllers: dict[str, str]) -> _Worker:
    parent, child = ctx.Pipe()
    process = ctx.Process(target=_worker_main, args=(child, controllers),
                          name="drifteval-worker", daemon=True)
    process.start()
    child.close()
    return _Worker(process, parent)


@dataclass
class _Worker:
    process: Any
    conn: Any
    task: list[RunSpec] | None = None
    handed_at: float = 0.0  # time.monotonic() when the task was sent
    started_at: float | None = None  # when the worker said it started it
    started_utc: datetime | None = None


class LocalPool:
    """The tasks on ``jobs`` worker processes of this machine, spawned as needed."""

    def __init__(self, jobs: int, run_timeout_s: float | None, stop: StopRequest) -> None:
        import multiprocessing

        self.jobs = jobs
        self.run_timeout_s = run_timeout_s
        self.stop = stop
        self.ctx = multiprocessing.get_context("spawn")
        self.workers: list[_Worker] = []
        self.source: Tasks | None = None
        self.start_failures: dict[str, int] = {}

    def run(self, specs: Iterable[RunSpec], deliver: Deliver) -> None:
        from multiprocessing.connection import wait

        self.source = source = Tasks(specs)
        try:
            while True:
                self._dispatch(source)
                busy = [w for w in self.workers if w.task is not None]
                if not busy:
                    return
                handles = [w.conn for w in busy] + [w.process.sentinel for w in busy]
                ready = set(wait(handles, timeout=self._wait_s(busy)))
                for w in busy:
                    if w.conn in ready or w.process.sentinel in ready:
                        self._service(w, deliver)
                self._enforce_limits(deliver)
                self.stop.check()  # after whole tasks: a task's results are stored together
        finally:
            self._stop()

    def _spawn(self) -> _Worker:
        from drifteval.control.registry import registered

        while _KEPT or _EARLY:  # kept or started early: told the controllers registered since
            worker = (_KEPT or _EARLY).pop(0)
            if not worker.process.is_alive():
                continue
            try:
                worker.conn.send(("controllers", registered()))
            except OSError:
                continue  # it died waiting
            self.workers.append(worker)
            return worker
        worker = _start_worker(self.ctx, registered())
        self.workers.append(worker)
        return worker

    def _dispatch(self, source: Tasks) -> None:
        while True:
            idle = [w for w in self.workers if w.task is None]
            if not idle and len(self.workers) >= self.jobs:
                return
            task = next(source, None)
            if task is None:
                return
            worker = idle[0] if idle else self._spawn()
            try:
                worker.conn.send(task)
            except OSError:  # it died idle: the task never reached it
                self._retire(worker)
                source.requeue(task)
                continue
            worker.task, worker.handed_at = task, time.monotonic()
            worker.started_at = worker.started_utc = None

    def _service(self, w: _Worker, deliver: Deliver) -> None:
        try:
            while w.conn.poll():
                kind, payload = w.conn.recv()
                if kind == "started":
                    w.started_at, w.started_utc = time.monotonic(), datetime.now(timezone.utc)
                elif kind == "result":
                    task, w.task = w.task, None
                    # hand out the next task before storing these results (the store syncs
                    # each file to disk, time the worker would otherwise wait idle), which
                    # also makes the progress's count of running runs include it
                    self._dispatch(self.source)
                    for result, spec in zip(payload, task):
                        deliver(result, spec, self._running())
                    return  # if it died right after, the next hand-over finds out
        except (EOFError, OSError):
            pass
        else:
            if w.process.is_alive():
                return
        # the worker is gone with its task
        w.process.join(timeout=5)
        task, exitcode, pid = w.task, w.process.exitcode, w.process.pid
        self._retire(w)
        if task is None:
            return
        first = task[0].run_id
        if w.started_at is None and self.start_failures.get(first, 0) < MAX_START_FAILURES:
            self.start_failures[first] = self.start_failures.get(first, 0) + 1
            self.source.requeue(task)  # it died before the task began
            return
        wall = (time.monotonic() - (w.started_at or w.handed_at)) / len(task)
        during = "the run" if len(task) == 1 else f"its batch of {len(task)} runs"
        message = f"the worker process (pid {pid}) {describe_exit(exitcode)} during {during}"
        for spec in task:
            deliver(failed_result(spec, WORKER_DIED, message, pid=pid, started_at=w.started_utc,
                                  wall_time_s=wall), spec, self._running())

    def _enforce_limits(self, deliver: Deliver) -> None:
        now = time.monotonic()
        for w in [w for w in self.workers if w.task is not None]:
            over = self._deadline(w) is not None and now > self._deadline(w)
            if not over:
                continue
            task, pid = w.task, w.process.pid
            w.process.kill()
            w.process.join(timeout=10)
            self._retire(w)
            if w.started_at is None:
                message = (f"the worker process (pid {pid}) did not start the run within "
                           f"{WORKER_START_ALLOWANCE_S:g} s: killed")
            else:
                message = (f"no result within {limit_text(self.run_timeout_s, task)}: its "
                           f"worker process (pid {pid}) was killed")
            wall = (now - (w.started_at or w.handed_at)) / len(task)
            for spec in task:
                deliver(failed_result(spec, TIMEOUT, message, pid=pid, started_at=w.started_utc,
                                      wall_time_s=wall), spec, self._running())

    def _deadline(self, w: _Worker) -> float | None:
        limit = task_limit(self.run_timeout_s, w.task)
        if w.started_at is None:
            return w.handed_at + WORKER_START_ALLOWANCE_S + (limit or 0.0)
        return None if limit is None else w.started_at + limit

    def _wait_s(self, busy: list[_Worker]) -> float:
        deadlines = [d for d in (self._deadline(w) for w in busy) if d is not None]
        if not deadlines:
            return 5.0
        return min(5.0, max(0.01, min(deadlines) - time.monotonic() + 0.01))

    def _running(self) -> int:
        return sum(len(w.task) for w in self.workers if w.task is not None)

    def _retire(self, w: _Worker) -> None:
        try:
            w.conn.close()
        except OSError:
            pass
        if w in self.workers:
            self.workers.remove(w)

    def _stop(self) -> None:
        """Idle workers are told to exit, or kept for the next pool (:func:`keep_workers`);
        busy ones (an interruption) are killed. A Ctrl-C from here on is noted, not raised:
        cut short, the stop would leave workers running."""
        self.stop.stopping = True
        if _KEEPING[0] and not self.stop.requested:
            for w in [w for w in self.workers if w.task is None and w.process.is_alive()]:
                self.workers.remove(w)
                _KEPT.append(w)
        for w in list(self.workers):
            if w.task is None:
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
