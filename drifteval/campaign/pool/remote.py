"""Tasks run through joblib's active backend when it is not the default: a Dask cluster
(:class:`DaskBackend`) or any other joblib backend (:class:`JoblibBackend`).

- Dask (the caller made joblib's ``dask`` backend active with ``parallel_config``,
  :mod:`drifteval.campaign.pool.dask`): every task is submitted at once as its own future
  through the backend's ``distributed.Client``; the scheduler retries a task whose worker died
  (``distributed.scheduler.allowed-failures``), and one that still fails (``KilledWorker``) ends
  its runs as ``worker_died``, as on the local pool.
- Another joblib backend runs the same tasks through ``joblib.Parallel``.
- On both, a task runs as :func:`run_task_remotely` in a process this one does not manage: with
  this process's controllers, under its time limit in a thread of its own; past the limit it
  returns its runs as ``timeout`` rows, the rows a local pool writes, and the stuck thread is
  sent :class:`RunTimeout`, which stops a run stuck in Python code at its next bytecode, but not
  a call stuck in C, whose thread stays behind on that worker (daemonic, it blocks nothing but
  its core).
"""

from __future__ import annotations

import os
import time
from datetime import datetime, timezone
from typing import Any, Iterable

from drifteval.campaign.expand import RunSpec
from drifteval.campaign.pool.signals import StopRequest
from drifteval.campaign.pool.tasks import Deliver, RunTimeout, Tasks, failed_result, limit_text
from drifteval.campaign.pool.tasks import task_limit
from drifteval.campaign.runner import RunResult, prepare_process, run_task
from drifteval.campaign.store import TIMEOUT, WORKER_DIED


def active_backend() -> tuple[str, Any]:
    """``local`` (loky or sequential: the joblib default; the pool's own workers then),
    ``dask`` (with its client) or ``joblib`` (another backend chosen with
    ``joblib.parallel_config``)."""
    from joblib.parallel import get_active_backend

    backend, _ = get_active_backend()
    name = type(backend).__name__
    if name in ("LokyBackend", "SequentialBackend"):
        return "local", None
    if name == "DaskDistributedBackend":
        return "dask", backend.client
    return "joblib", None


def _registered() -> dict[str, str]:
    from drifteval.control.registry import registered

    return registered()


def run_task_remotely(task: list[RunSpec] | RunSpec, controllers: dict[str, str],
                      run_timeout_s: float | None = None) -> list[RunResult]:
    """The task a Dask or joblib worker runs: :func:`run_task` of ``task`` with this process's
    controllers, in a thread of its own under the task's limit (:func:`task_limit`): past it,
    its runs are ``timeout`` rows, as on the local pool, and the thread is asked to stop
    (:func:`_stop_thread`)."""
    from drifteval.control.registry import adopt

    adopt(controllers)
    task = [task] if isinstance(task, RunSpec) else list(task)
    limit = task_limit(run_timeout_s, task)
    if limit is None:
        return run_task(task, worker=False)
    prepare_process()  # outside the limit: an import it interrupts would break this worker
    import threading

    box: dict[str, Any] = {}

    def target() -> None:
        try:
            box["results"] = run_task(task, worker=False)
        except BaseException as exc:  # noqa: BLE001 - handed to the task's own thread
            box["error"] = exc

    started_at, t0 = datetime.now(timezone.utc), time.perf_counter()
    # a new thread inherits this thread's core affinity (pool.dask.pin_worker_process)
    thread = threading.Thread(target=target, name="drifteval-run", daemon=True)
    thread.start()
    thread.join(limit)
    if thread.is_alive():
        _stop_thread(thread)
        wall = (time.perf_counter() - t0) / len(task)
        message = (f"no result within {limit_text(run_timeout_s, task)}: stopped (its thread "
                   f"on the Dask worker was sent RunTimeout)")
        return [failed_result(spec, TIMEOUT, message, pid=os.getpid(), started_at=started_at,
                              wall_time_s=wall) for spec in task]
    if "error" in box:
        raise box["error"]
    return box["results"]


def _stop_thread(thread) -> None:
    """Raise :class:`RunTimeout` in ``thread`` at its next Python bytecode (a call stuck in C
    is not interrupted: the thread ends when it returns)."""
    import ctypes

    ctypes.pythonapi.PyThreadState_SetAsyncExc(ctypes.c_ulong(thread.ident),
                                               ctypes.py_object(RunTimeout))


class DaskBackend:
    """Every task at once, as its own future of ``client``: the scheduler hands them to workers
    as they free up or join; a future that failed because its workers died makes its runs
    ``worker_died`` rows."""

    def __init__(self, client, run_timeout_s: float | None, stop: StopRequest) -> None:
        self.client = client
        self.run_timeout_s = run_timeout_s
        self.stop = stop

    def run(self, specs: Iterable[RunSpec], deliver: Deliver) -> None:
        from distributed import KilledWorker, as_completed

        client, run_timeout_s = self.client, self.run_timeout_s
        controllers = _registered()
        by_key: dict[str, list[RunSpec]] = {}
        futures = []
        for task in Tasks(specs):
            future = client.submit(run_task_remotely, task, controllers, run_timeout_s,
                                   pure=False, key=f"drifteval-run-{task[0].run_id}-{len(task)}-"
                                                   f"{os.urandom(4).hex()}")
            by_key[future.key] = task
            futures.append(future)
        running = sum(len(task) for task in by_key.values())
        # the backend's client is not the process default (pool.dask opens it with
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
                                   f"{' '.join(str(err).split())})")
                        results = [failed_result(spec, WORKER_DIED, message) for spec in task]
                    future.release()
                    for result, spec in zip(results, task):
                        running -= 1
                        deliver(result, spec, min(running, len(client.ncores()) or 1))
                    self.stop.check()
            finally:
                for future in futures:
                    if future.key in by_key:
                        future.cancel()


class JoblibBackend:
    """A joblib backend other than loky, sequential and dask: one ``Parallel`` over the tasks."""

    def __init__(self, jobs: int, run_timeout_s: float | None, stop: StopRequest) -> None:
        self.jobs = jobs
        self.run_timeout_s = run_timeout_s
        self.stop = stop

    def run(self, specs: Iterable[RunSpec], deliver: Deliver) -> None:
        from joblib import Parallel, delayed

        jobs = self.jobs
        tasks = list(Tasks(specs))
        parallel = Parallel(n_jobs=jobs, return_as="generator_unordered", batch_size=1)
        results = parallel(delayed(run_task_remotely)(task, _registered(), self.run_timeout_s)
                           for task in tasks)
        by_id = {spec.run_id: spec for task in tasks for spec in task}
        try:
            for batch in results:
                for result in batch:
                    deliver(result, by_id[result.run_id], jobs)
                self.stop.check()
        finally:
            results.close()
