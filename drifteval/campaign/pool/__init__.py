"""The worker pool: runs stream through :func:`drifteval.campaign.runner.run_task`, one task per
worker at a time, so a worker that dies or hangs costs its own task and nothing else.

:func:`run_pool` groups the runs into tasks (:mod:`~drifteval.campaign.pool.tasks`: batches of
device runs, one task per host run, a task's time limit) and hands them to one backend, an object
with ``run(specs, deliver)`` (:class:`~drifteval.campaign.pool.tasks.Backend`), picked from
``jobs`` and joblib's active backend:

- :class:`~drifteval.campaign.pool.inline.InlineRunner` (``--jobs 1``): in this process, the
  time limit a ``SIGALRM``;
- :class:`~drifteval.campaign.pool.local.LocalPool` (``--jobs N > 1``, executor ``local``):
  spawned worker processes of this machine, each handed one task at a time, a worker that dies
  or passes its limit replaced;
- :class:`~drifteval.campaign.pool.remote.DaskBackend` (executor ``dask``: joblib's dask backend
  made active by :mod:`drifteval.campaign.pool.dask`) and
  :class:`~drifteval.campaign.pool.remote.JoblibBackend` (any other joblib backend): each task
  as :func:`~drifteval.campaign.pool.remote.run_task_remotely` on workers this process does not
  manage.

Whatever the backend: results are delivered per run, as their task finishes, to ``on_result``
in this process (the only writer); a run id that arrives twice is handed on once; the progress
counts runs (:mod:`~drifteval.campaign.pool.progress`); Ctrl-C or SIGTERM stops the workers and
returns with ``interrupted = True`` (:mod:`~drifteval.campaign.pool.signals`).

The names other modules use are imported here. :func:`run_pool` and :func:`prestart` read
joblib's active backend through ``_backend`` here; any other name (``run_task``, a constant) is
read by its submodule, so a test replaces it there (e.g. ``pool.inline.run_task``).
"""

from __future__ import annotations

import os
import sys
import time
from dataclasses import dataclass
from typing import Callable, Iterable

from drifteval._deprecation import former_names
from drifteval.campaign.expand import RunSpec
from drifteval.campaign.pool.inline import InlineRunner, raise_timeout  # noqa: F401
from drifteval.campaign.pool.local import LocalPool, describe_exit, discard_prestarted  # noqa: F401
from drifteval.campaign.pool.local import keep_workers, start_early, warm_up  # noqa: F401
from drifteval.campaign.pool.progress import Progress, RichProgress  # noqa: F401
from drifteval.campaign.pool.remote import DaskBackend, JoblibBackend, run_task_remotely
from drifteval.campaign.pool.remote import active_backend as _backend
from drifteval.campaign.pool.signals import HeldInterrupts, StopRequest  # noqa: F401
from drifteval.campaign.pool.signals import defer_interrupts  # noqa: F401
from drifteval.campaign.pool.tasks import Backend, RunTimeout, Tasks, failed_result  # noqa: F401
from drifteval.campaign.pool.tasks import limit_text, task_limit  # noqa: F401
from drifteval.campaign.runner import RunResult

# run_on_dask_worker: the former name of run_task_remotely, which serves every joblib backend,
# not only Dask's (deprecated)
__getattr__ = former_names(__name__, {"run_on_dask_worker": ("run_task_remotely",
                                                              lambda: run_task_remotely)})


@dataclass
class PoolOutcome:
    n_done: int  # results received and handed to on_result
    n_failed: int  # of which status != "ok"
    interrupted: bool
    elapsed_s: float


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
    stop = StopRequest()
    try:
        progress.start(total, jobs)
        pick_backend(jobs, run_timeout_s, stop).run(specs, deliver)
    except KeyboardInterrupt:
        interrupted = True
    finally:
        stop.restore()
        progress.close()
    interrupted = interrupted or stop.requested  # a Ctrl-C noted while the workers stopped
    return PoolOutcome(counts["done"], counts["failed"], interrupted, time.perf_counter() - t0)


def prestart(jobs: int) -> None:
    """Start ``jobs`` local workers now, for the next local pool of this process, so that they
    import while the caller reads the folder and expands the spec; a no-op for one job (runs
    then go inline) or another joblib backend. :func:`discard_prestarted` ends those no pool
    took."""
    if jobs >= 2 and _backend()[0] == "local":
        start_early(jobs)


def pick_backend(jobs: int, run_timeout_s: float | None, stop: StopRequest) -> Backend:
    """The backend of a pool of ``jobs`` workers: joblib's active one when it is Dask or
    another than its default, else this process for one job and local workers for more."""
    kind, client = _backend()
    if kind == "dask":
        return DaskBackend(client, run_timeout_s, stop)
    if kind == "joblib":
        return JoblibBackend(jobs, run_timeout_s, stop)
    if jobs == 1:
        return InlineRunner(run_timeout_s, stop)
    return LocalPool(jobs, run_timeout_s, stop)
