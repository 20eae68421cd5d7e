"""The worker pool: runs stream through :func:`drifteval.campaign.runner.run_task`, one task per
worker at a time, so a worker that dies or hangs costs its own task and nothing else.

- Tasks (:class:`Tasks`): runs a controller can simulate on the device (the ESC) go in batches
  of up to :data:`~drifteval.sim.closed_loop.BATCH_LANES` runs of one
  :func:`~drifteval.campaign.runner.batch_key` (controller, shape, speed), grouped from the run
  stream as they come (a run waits for its batch behind at most :data:`LOOKAHEAD_BATCHES` full
  batches of others),
  and run as one vmapped call; any other run (the MPC, a host-side plugin) is a task of its own.
  Every mode (``--jobs 1``, local workers, Dask, a retry, a resume) runs every device run in a
  padded batch, so a run's bits never depend on the mode, the grouping or the worker count. A
  task's time limit is ``run_timeout_s`` times its number of runs; a failure of the task (its
  worker died, its limit passed) is the failure of each of its runs, which ``--retry-failed``
  runs again. Results are delivered per run, as their task finishes.
- Local (``--jobs N > 1``): ``N`` worker processes, spawned (fresh interpreters, never a fork of
  this process, which may have JAX loaded). This process hands each worker one task (a list of
  :class:`~drifteval.campaign.expand.RunSpec`) at a time over a pipe and waits on the pipes and
  the processes together, so it always knows which runs are on which worker (a joblib/loky batch
  only says that *some* worker died, and loky then breaks the whole executor):

  - a worker that dies (OOM kill, segfault, ``kill -9``) ends its task's runs as
    ``worker_died``, with the signal or exit code in the message; a new worker takes its place
    and the other runs go on (``--retry-failed`` runs them again);
  - a task past its limit of wall time (from its start on the worker) has its worker killed and
    its runs end as ``timeout``; a new worker takes its place.

  Each worker pins itself to a free core on its first run (:func:`runner.pin_to_free_core`),
  dies with this process (``PR_SET_PDEATHSIG``), ignores Ctrl-C (this process stops it), keeps
  its compiled functions for every later run, and gets the controllers registered in this
  process (:data:`drifteval.control.registry.CONTROLLERS`, e.g. a plugin added at run time).
- ``--jobs 1`` runs in this process, pinned to one core for the duration like a worker; the time
  limit is a ``SIGALRM`` there (:class:`_Alarm`), which interrupts Python code but not a call
  stuck in C, and only ever raises inside the task (a limit that passes as the task ends, or
  one of a microsecond, cannot stop this process).
- A Dask cluster (the caller made joblib's ``dask`` backend active with ``parallel_config``,
  :mod:`drifteval.campaign.dask_backend`): every task is submitted at once as its own future
  through the backend's ``distributed.Client``; the scheduler retries a task whose worker died
  (``distributed.scheduler.allowed-failures``), and one that still fails (``KilledWorker``) ends
  its runs as ``worker_died``, as on the local pool. The time limit holds there too
  (:func:`run_on_dask_worker`): the task runs in a thread of its own and, past the limit,
  returns its runs as ``timeout`` rows, the rows a local pool writes; the stuck thread is sent
  :class:`RunTimeout`, which stops a run stuck in Python code at its next bytecode, but not a
  call stuck in C, whose thread stays behind on that worker (daemonic, it blocks nothing but
  its core). Any other joblib backend runs through ``joblib.Parallel`` with the same tasks.
- A run id that arrives twice is handed on once.
- Ctrl-C (or SIGTERM): the results that arrived are already stored; the workers are stopped
  (a second Ctrl-C meanwhile does not cut that short); :func:`run_pool` returns with
  ``interrupted = True``, also when Python dropped the KeyboardInterrupt in a finalizer
  (:class:`_StopRequest`). What the caller does next (the tables) it can shield from a further
  Ctrl-C with :func:`defer_interrupts`.
- Progress (in runs, not tasks): a rich progress bar (done, failed, running, ETA) when stderr
  is a terminal, else a log line every ``log_every`` runs or ``log_seconds`` seconds, and one
  per failed run.
"""

from __future__ import annotations

import os
import signal
import socket
import sys
import time
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import datetime, timezone
from typing import Any, Callable, Iterable, Iterator, TextIO

from drifteval.campaign.expand import RunSpec
from drifteval.campaign.runner import RunResult, config_columns, pin_to_free_core, release_core
from drifteval.campaign.runner import batch_key, run_task
from drifteval.campaign.store import TIMEOUT, WORKER_DIED

# A worker that has not said it started its run this long after it was handed over is treated
# as hung (a spawned interpreter imports drifteval and JAX in a few seconds).
WORKER_START_ALLOWANCE_S = 120.0
# A worker that dies before it starts a task (e.g. at import) gets the task again this many times.
MAX_START_FAILURES = 2
# Runs held back at most while device runs wait for a full batch of their key (Tasks), in
# batches of BATCH_LANES: room for eight keys' batches to fill at once.
LOOKAHEAD_BATCHES = 8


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
    stop = _StopRequest()
    try:
        progress.start(total, jobs)
        kind, client = _backend()
        if kind == "dask":
            _run_dask(client, specs, deliver, run_timeout_s, stop)
        elif kind == "joblib":
            _run_joblib(specs, jobs, deliver, run_timeout_s, stop)
        elif jobs == 1:
            _run_here(specs, deliver, run_timeout_s, stop)
        else:
            _LocalPool(jobs, run_timeout_s, stop).run(specs, deliver)
    except KeyboardInterrupt:
        interrupted = True
    finally:
        stop.restore()
        progress.close()
    interrupted = interrupted or stop.requested  # a Ctrl-C noted while the workers stopped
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


# -- tasks ---------------------------------------------------------------------------------------


class Tasks:
    """The tasks of a stream of runs (an iterator of lists of :class:`RunSpec`), in stream
    order as far as batching allows: a run with a :func:`~drifteval.campaign.runner.batch_key`
    waits until ``lanes`` runs of its key have come and goes with them as one task (or with
    fewer: when the stream ends, or when ``lookahead`` runs are held back, the oldest key's runs
    go); any other run is a task of its own, at once. ``requeue`` puts a task back in front."""

    def __init__(self, specs: Iterable[RunSpec], *, key: Callable[[RunSpec], Any] = batch_key,
                 lanes: int | None = None, lookahead: int | None = None) -> None:  # fmt: skip
        if lanes is None:
            from drifteval.sim.closed_loop import BATCH_LANES

            lanes = BATCH_LANES
        self.source: Iterator[RunSpec] = iter(specs)
        self.key, self.lanes = key, lanes
        self.lookahead = LOOKAHEAD_BATCHES * lanes if lookahead is None else lookahead
        self.groups: dict[Any, list[RunSpec]] = {}
        self.held = 0
        self.exhausted = False
        self.requeued: list[list[RunSpec]] = []

    def __iter__(self) -> Tasks:
        return self

    def __next__(self) -> list[RunSpec]:
        if self.requeued:
            return self.requeued.pop(0)
        while True:
            full = next((k for k, g in self.groups.items() if len(g) >= self.lanes), None)
            if full is not None:
                return self._take(full)
            if self.exhausted or self.held >= self.lookahead:
                if not self.groups:
                    raise StopIteration
                return self._take(next(iter(self.groups)))  # the oldest key
            spec = next(self.source, None)
            if spec is None:
                self.exhausted = True
                continue
            key = self.key(spec)
            if key is None:
                return [spec]
            self.groups.setdefault(key, []).append(spec)
            self.held += 1

    def requeue(self, task: list[RunSpec]) -> None:
        self.requeued.insert(0, task)

    def _take(self, key) -> list[RunSpec]:
        group = self.groups[key]
        task, rest = group[: self.lanes], group[self.lanes :]
        if rest:
            self.groups[key] = rest
        else:
            del self.groups[key]
        self.held -= len(task)
        return task


def task_limit(run_timeout_s: float | None, task: list[RunSpec]) -> float | None:
    """A task's wall-clock limit: the per-run limit times its runs."""
    return None if run_timeout_s is None else run_timeout_s * len(task)


def limit_text(run_timeout_s: float, task: list[RunSpec]) -> str:
    """``the 12 s limit`` / ``the 96 s limit of its batch of 8 runs (12 s each)``."""
    if len(task) == 1:
        return f"the {run_timeout_s:g} s limit"
    return (f"the {run_timeout_s * len(task):g} s limit of its batch of {len(task)} runs "
            f"({run_timeout_s:g} s each)")


# -- in this process -------------------------------------------------------------------------------


def _run_here(specs: Iterable[RunSpec], deliver, run_timeout_s: float | None,
              stop: _StopRequest) -> None:  # fmt: skip
    """``--jobs 1``: run in this process, pinned to one core for the duration."""
    pin_to_free_core()
    alarm = _Alarm() if run_timeout_s is not None and _can_alarm() else None
    try:
        for task in Tasks(specs):
            started_at, t0 = datetime.now(timezone.utc), time.perf_counter()
            try:
                if alarm is not None:
                    results = alarm.run(task, task_limit(run_timeout_s, task))
                else:
                    results = run_task(task, worker=False)
            except RunTimeout:
                wall = (time.perf_counter() - t0) / len(task)
                message = f"no result within {limit_text(run_timeout_s, task)}: stopped"
                results = [failed_result(spec, TIMEOUT, message, pid=os.getpid(),
                                         started_at=started_at, wall_time_s=wall)
                           for spec in task]  # fmt: skip
            for i, (result, spec) in enumerate(zip(results, task)):
                deliver(result, spec, len(task) - i)
            stop.check()
    finally:
        if alarm is not None:
            alarm.close()
        release_core()


def _can_alarm() -> bool:
    import threading

    return hasattr(signal, "setitimer") and threading.current_thread() is threading.main_thread()


class _Alarm:
    """The time limit of a task run in this process: a ``SIGALRM`` past the limit, then every
    :attr:`REPEAT_S` until the task ends, whose handler raises :class:`RunTimeout`
    (:func:`_raise_timeout`) only inside the task (:func:`_in_limit` on the stack). An alarm
    that comes as the task ends, or before it starts (a limit of a microsecond; the next one
    lands in the task), is ignored: raised there, it would escape the code that disarms the
    timer, which, once the default handler is back, would then kill the process."""

    REPEAT_S = 0.05

    def __init__(self) -> None:
        self.previous = signal.signal(signal.SIGALRM, self._handler)
        self.fired = False

    def run(self, task: list[RunSpec], limit: float) -> list[RunResult]:
        """:func:`run_task` of ``task``; RunTimeout past ``limit`` seconds, also when the code
        it interrupted turned it into an error of its own (JAX re-raises what a trace or a
        compilation meets as a runtime error): the task's results then are not its own."""
        self.fired = False
        signal.setitimer(signal.ITIMER_REAL, limit, self.REPEAT_S)
        try:
            results = _in_limit(task)
        finally:
            signal.setitimer(signal.ITIMER_REAL, 0)
        if self.fired:
            raise RunTimeout
        return results

    def _handler(self, signum, frame) -> None:
        while frame is not None:
            if frame.f_code is _in_limit.__code__:
                self.fired = True
                _raise_timeout(signum, frame)
            frame = frame.f_back

    def close(self) -> None:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, self.previous)


def _in_limit(task: list[RunSpec]) -> list[RunResult]:
    """The task under an :class:`_Alarm`: the only frame below which it raises."""
    return run_task(task, worker=False)


def _raise_timeout(signum, frame):
    # Python drops an exception raised where it cannot propagate (a gc callback such as JAX's,
    # a __del__), and the run would then go on past its limit: the alarm repeats every 50 ms
    # until the caller has caught one and disarmed it.
    signal.setitimer(signal.ITIMER_REAL, 0.05)
    raise RunTimeout


# -- local worker processes ------------------------------------------------------------------------


def _worker_main(conn, controllers: dict[str, str]) -> None:
    """A worker: one task (a list of runs) at a time from ``conn``, ``("started", run ids)``
    then ``("result", [RunResult, ...])`` back; exits when the pipe closes or on ``None``."""
    from drifteval.campaign.runner import die_with_parent
    from drifteval.control.registry import CONTROLLERS

    die_with_parent()
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle
    CONTROLLERS.update(controllers)
    warm_up()
    while True:
        try:
            task = conn.recv()
        except (EOFError, OSError):
            return
        if task is None:
            return
        if isinstance(task, tuple) and task[0] == "controllers":  # a worker started early
            CONTROLLERS.update(task[1])
            continue
        conn.send(("started", [spec.run_id for spec in task]))
        conn.send(("result", run_task(task, worker=True)))


def warm_up() -> None:
    """What every worker needs before its first run, done while it waits for it: the simulator
    and the built-in controllers imported (JAX configured with them)."""
    import drifteval.campaign.runner  # noqa: F401
    import drifteval.control.esc  # noqa: F401
    import drifteval.control.mpc.controller  # noqa: F401


# Workers started before the pool that uses them (:func:`prestart`): they import while the
# parent reads the folder and expands the spec.
_EARLY: list[_Worker] = []


def prestart(jobs: int) -> None:
    """Start ``jobs`` local workers now, for the next local pool of this process; a no-op for
    one job (runs then go inline) or another joblib backend. :func:`discard_prestarted` ends
    those no pool took."""
    if jobs < 2 or _backend()[0] != "local" or _EARLY:
        return
    import multiprocessing

    ctx = multiprocessing.get_context("spawn")
    for _ in range(jobs):
        _EARLY.append(_start_worker(ctx, {}))


def discard_prestarted() -> None:
    while _EARLY:
        w = _EARLY.pop()
        try:
            w.conn.send(None)
            w.conn.close()
        except OSError:
            pass
        w.process.join(timeout=5)
        if w.process.is_alive():
            w.process.kill()


def _start_worker(ctx, controllers: dict[str, str]) -> _Worker:
    parent, child = ctx.Pipe()
    process = ctx.Process(target=_worker_main, args=(child, controllers),
                          name="drifteval-worker", daemon=True)  # fmt: skip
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


class _LocalPool:
    def __init__(self, jobs: int, run_timeout_s: float | None, stop: _StopRequest) -> None:
        import multiprocessing

        self.jobs = jobs
        self.run_timeout_s = run_timeout_s
        self.stop = stop
        self.ctx = multiprocessing.get_context("spawn")
        self.workers: list[_Worker] = []
        self.source: Tasks | None = None
        self.start_failures: dict[str, int] = {}

    def run(self, specs: Iterable[RunSpec], deliver) -> None:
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
        from drifteval.control.registry import CONTROLLERS

        while _EARLY:  # one started early, told the controllers registered since
            worker = _EARLY.pop(0)
            try:
                worker.conn.send(("controllers", dict(CONTROLLERS)))
            except OSError:
                continue  # it died waiting
            self.workers.append(worker)
            return worker
        worker = _start_worker(self.ctx, dict(CONTROLLERS))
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

    def _service(self, w: _Worker, deliver) -> None:
        try:
            while w.conn.poll():
                kind, payload = w.conn.recv()
                if kind == "started":
                    w.started_at, w.started_utc = time.monotonic(), datetime.now(timezone.utc)
                elif kind == "result":
                    task, w.task = w.task, None
                    # hand out the next task before storing these results (the store syncs
                    # each file: about 20 ms a run, a worker's idle time otherwise), which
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
                                  wall_time_s=wall), spec, self._running())  # fmt: skip

    def _enforce_limits(self, deliver) -> None:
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
                           f"{WORKER_START_ALLOWANCE_S:g} s: killed")  # fmt: skip
            else:
                message = (f"no result within {limit_text(self.run_timeout_s, task)}: its "
                           f"worker process (pid {pid}) was killed")  # fmt: skip
            wall = (now - (w.started_at or w.handed_at)) / len(task)
            for spec in task:
                deliver(failed_result(spec, TIMEOUT, message, pid=pid, started_at=w.started_utc,
                                      wall_time_s=wall), spec, self._running())  # fmt: skip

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
        """Idle workers are told to exit; busy ones (an interruption) are killed. A Ctrl-C from
        here on is noted, not raised: cut short, the stop would leave workers running."""
        self.stop.stopping = True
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


# -- Dask and other joblib backends ----------------------------------------------------------------


def _registered() -> dict[str, str]:
    from drifteval.control.registry import CONTROLLERS

    return dict(CONTROLLERS)


def run_on_dask_worker(task: list[RunSpec] | RunSpec, controllers: dict[str, str],
                       run_timeout_s: float | None = None) -> list[RunResult]:  # fmt: skip
    """The task a Dask worker runs: :func:`run_task` of ``task`` with this process's
    controllers, in a thread of its own under the task's limit (:func:`task_limit`): past it,
    its runs are ``timeout`` rows, as on the local pool, and the thread is asked to stop
    (:func:`_stop_thread`)."""
    from drifteval.control.registry import CONTROLLERS

    CONTROLLERS.update(controllers)
    task = [task] if isinstance(task, RunSpec) else list(task)
    limit = task_limit(run_timeout_s, task)
    if limit is None:
        return run_task(task, worker=False)
    import threading

    box: dict[str, Any] = {}

    def target() -> None:
        try:
            box["results"] = run_task(task, worker=False)
        except BaseException as exc:  # noqa: BLE001 - handed to the task's own thread
            box["error"] = exc

    started_at, t0 = datetime.now(timezone.utc), time.perf_counter()
    # a new thread inherits this thread's core affinity (dask_backend.pin_worker_process)
    thread = threading.Thread(target=target, name="drifteval-run", daemon=True)
    thread.start()
    thread.join(limit)
    if thread.is_alive():
        _stop_thread(thread)
        wall = (time.perf_counter() - t0) / len(task)
        message = (f"no result within {limit_text(run_timeout_s, task)}: stopped (its thread "
                   f"on the Dask worker was sent RunTimeout)")  # fmt: skip
        return [failed_result(spec, TIMEOUT, message, pid=os.getpid(), started_at=started_at,
                              wall_time_s=wall) for spec in task]  # fmt: skip
    if "error" in box:
        raise box["error"]
    return box["results"]


def _stop_thread(thread) -> None:
    """Raise :class:`RunTimeout` in ``thread`` at its next Python bytecode (a call stuck in C
    is not interrupted: the thread ends when it returns)."""
    import ctypes

    ctypes.pythonapi.PyThreadState_SetAsyncExc(ctypes.c_ulong(thread.ident),
                                               ctypes.py_object(RunTimeout))  # fmt: skip


def _run_dask(client, specs: Iterable[RunSpec], deliver, run_timeout_s: float | None,
              stop: _StopRequest) -> None:  # fmt: skip
    """Every task at once, as its own future: the scheduler hands them to workers as they free
    up or join; a future that failed because its workers died makes its runs ``worker_died``
    rows."""
    from distributed import KilledWorker, as_completed

    controllers = _registered()
    by_key: dict[str, list[RunSpec]] = {}
    futures = []
    for task in Tasks(specs):
        future = client.submit(run_on_dask_worker, task, controllers, run_timeout_s, pure=False,
                               key=f"drifteval-run-{task[0].run_id}-{len(task)}-"
                                   f"{os.urandom(4).hex()}")  # fmt: skip
        by_key[future.key] = task
        futures.append(future)
    running = sum(len(task) for task in by_key.values())
    # the backend's client is not the process default (dask_backend opens it with
    # set_as_default=False, so a user's own client is left alone): make it current here
    with client.as_current():
        try:
            for future in as_completed(futures):
                task = by_key.pop(future.key)
                if future.status == "finished":
                    results = future.result()
                else:
                    err = future.exception()
                    if not isinstance(err, KilledWorker):
                        raise err
                    message = ("the Dask workers running it died (KilledWorker: "
                               f"{' '.join(str(err).split())})")  # fmt: skip
                    results = [failed_result(spec, WORKER_DIED, message) for spec in task]
                future.release()
                for result, spec in zip(results, task):
                    running -= 1
                    deliver(result, spec, min(running, len(client.ncores()) or 1))
                stop.check()
        finally:
            for future in futures:
                if future.key in by_key:
                    future.cancel()


def _run_joblib(specs: Iterable[RunSpec], jobs: int, deliver, run_timeout_s: float | None,
                stop: _StopRequest) -> None:  # fmt: skip
    """A joblib backend other than loky and dask: one ``Parallel`` over the tasks."""
    from joblib import Parallel, delayed

    tasks = list(Tasks(specs))
    parallel = Parallel(n_jobs=jobs, return_as="generator_unordered", batch_size=1)
    results = parallel(delayed(run_on_dask_worker)(task, _registered(), run_timeout_s)
                       for task in tasks)  # fmt: skip
    by_id = {spec.run_id: spec for task in tasks for spec in task}
    try:
        for batch in results:
            for result in batch:
                deliver(result, by_id[result.run_id], jobs)
            stop.check()
    finally:
        results.close()


class _StopRequest:
    """Ctrl-C (SIGINT) and SIGTERM while a pool runs: the handler raises KeyboardInterrupt
    and remembers that it did. Python drops an exception raised where it cannot propagate (a
    ``__del__`` such as pyarrow's ``ParquetWriter.__del__``, a gc callback such as JAX's; seen
    as "Exception ignored in ..."), and the campaign would then run to its end as if the key
    had never been pressed; so every backend also checks the request once a task's results
    are stored (all of a batch's, none lost), and the local pool at each wake-up too (at most
    5 s apart). With ``--jobs 1``, Dask or joblib a dropped request so takes effect when the
    task running at the time ends.

    Once the pool stops (``stopping``: the local pool's workers are being stopped), a further
    request is noted and not raised, so a second Ctrl-C cannot cut the stop short.

    Installed in the main thread only (elsewhere the handlers stay as they are); a SIGINT this
    process ignores (a background job of a non-interactive shell) stays ignored."""

    def __init__(self) -> None:
        self.requested = False
        self.stopping = False
        self.previous: dict[int, Any] = {}
        try:
            for signum in (signal.SIGINT, signal.SIGTERM):
                if signum == signal.SIGINT and signal.getsignal(signum) == signal.SIG_IGN:
                    continue
                self.previous[signum] = signal.signal(signum, self._handler)
        except ValueError:  # not the main thread
            pass

    def _handler(self, signum, frame):
        self.requested = True
        if not self.stopping:
            raise KeyboardInterrupt

    def check(self) -> None:
        """Raise the KeyboardInterrupt of a request whose own one was dropped."""
        if self.requested:
            raise KeyboardInterrupt

    def restore(self) -> None:
        for signum, handler in self.previous.items():
            # None: a handler not set from Python, which cannot be put back; the default then
            signal.signal(signum, signal.SIG_DFL if handler is None else handler)


class HeldInterrupts:
    """What :func:`defer_interrupts` noted: ``requested``, whether a Ctrl-C came."""

    def __init__(self) -> None:
        self.requested = False

    def _handler(self, signum, frame) -> None:
        self.requested = True


@contextmanager
def defer_interrupts() -> Iterator[HeldInterrupts]:
    """``with defer_interrupts() as held:`` a Ctrl-C (SIGINT) inside is noted
    (``held.requested``) instead of raised, for work a KeyboardInterrupt would only spoil:
    writing the tables after a pool (a second Ctrl-C, pressed while the first one's stop
    finishes, would otherwise end them half done, or interrupt their DuckDB query, whose error
    is no KeyboardInterrupt). The caller decides what a noted request means (e.g. a launch
    reported as interrupted). Main thread only (elsewhere nothing changes); an ignored SIGINT
    stays ignored."""
    held = HeldInterrupts()
    previous, installed = None, False
    try:
        if signal.getsignal(signal.SIGINT) != signal.SIG_IGN:
            previous, installed = signal.signal(signal.SIGINT, held._handler), True
    except ValueError:  # not the main thread
        pass
    try:
        yield held
    finally:
        if installed:  # None: a handler not set from Python, which cannot be put back
            signal.signal(signal.SIGINT, signal.SIG_DFL if previous is None else previous)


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
