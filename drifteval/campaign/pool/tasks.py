"""The tasks of a stream of runs, their time limits, the interface every backend offers, and the
row of a run that gave no result of its own.

- A task is a list of :class:`~drifteval.campaign.expand.RunSpec`, run by one
  :func:`~drifteval.campaign.runner.run_task` call. Runs a controller can simulate on the device
  (the ESC) go in batches of up to :data:`~drifteval.sim.closed_loop.BATCH_LANES` runs of one
  :func:`~drifteval.campaign.runner.batch_key` (controller, shape, speed), grouped from the run
  stream as they come (a run waits for its batch behind at most :data:`LOOKAHEAD_BATCHES` full
  batches of others), and run as one vmapped call; any other run (the MPC, a host-side plugin)
  is a task of its own. Every mode (``--jobs 1``, local workers, Dask, a retry, a resume) runs
  every device run in a padded batch, so a run's bits never depend on the mode, the grouping or
  the worker count.
- A task's time limit is ``run_timeout_s`` times its number of runs (:func:`task_limit`); a
  failure of the task (its worker died, its limit passed) is the failure of each of its runs
  (:func:`failed_result`), which ``--retry-failed`` runs again.
- Every backend is a :class:`Backend`: ``run(specs, deliver)`` runs the tasks of ``specs`` and
  hands each run's result to ``deliver`` as its task finishes.
"""

from __future__ import annotations

import socket
from datetime import datetime, timezone
from typing import Any, Callable, Iterable, Iterator, Protocol

from drifteval.campaign.expand import RunSpec
from drifteval.campaign.runner import RunResult, batch_key, config_columns

# Runs held back at most while device runs wait for a full batch of their key (Tasks), in
# batches of BATCH_LANES: room for eight keys' batches to fill at once.
LOOKAHEAD_BATCHES = 8

# ``deliver(result, spec, running)``: one run's result, in this process, with the number of runs
# running at that moment (for the progress).
Deliver = Callable[[RunResult, RunSpec, int], None]


class Backend(Protocol):
    """What runs a pool's tasks: the inline runner (``--jobs 1``), the local worker processes,
    a Dask cluster or another joblib backend. One object serves one :func:`run` call of the
    pool; it is built and used by one thread, the pool's caller (usually the main thread), and
    is not safe to share between threads or processes.

    The promises every backend keeps:

    - every spec of ``specs`` is delivered, as a :class:`~drifteval.campaign.runner.RunResult`
      (a run that could not run, a worker that died, a task past its limit: a failed result
      with its status, never a missing one); a task retried after its worker was lost may
      deliver a run twice, and the pool keeps the first;
    - the runs of one task are delivered together, one after the other, so that a stop between
      two tasks never splits a batch's rows;
    - ``deliver`` is called in the thread that called :meth:`run`, never concurrently, so it may
      write to the store without a lock of its own;
    - results are the same bits whichever backend runs them (the same ``run_task`` on the same
      specs; tests compare the local pool, inline and loopback Dask).
    """

    def run(self, specs: Iterable[RunSpec], deliver: Deliver) -> None:
        """Run every spec of ``specs`` and call ``deliver(result, spec, n_running)`` once per run
        as its task finishes; return when every run was delivered.

        ``specs`` is consumed lazily, as workers free up, grouped into tasks by :class:`Tasks`
        (a batch of device runs of one key, or one run), so a stream of 10^6 specs is never held
        whole. ``n_running``: about how many runs are in flight, for the progress line.

        Raises: :class:`KeyboardInterrupt` (or the pool's stop request, between two tasks), any
        exception of ``deliver``, and a cluster's own failure (a Dask future lost other than by
        its workers dying), each only after the backend's workers are stopped and its own
        resources released. A run's own failure (its controller raising, its time limit, its
        worker dying) never raises here: it is a failed result.
        """

class RunTimeout(BaseException):
    """A task past its limit: raised by the ``SIGALRM`` of an in-process run, or in the thread of
    a remote one (a BaseException, so the run's own ``except Exception`` does not turn it into an
    ``error`` row)."""


class Tasks:
    """The tasks of a stream of runs (an iterator of lists of :class:`RunSpec`), in stream
    order as far as batching allows: a run with a :func:`~drifteval.campaign.runner.batch_key`
    waits until ``lanes`` runs of its key have come and goes with them as one task (or with
    fewer: when the stream ends, or when ``lookahead`` runs are held back, the oldest key's runs
    go); any other run is a task of its own, at once. ``requeue`` puts a task back in front."""

    def __init__(self, specs: Iterable[RunSpec], *, key: Callable[[RunSpec], Any] = batch_key,
                 lanes: int | None = None, lookahead: int | None = None) -> None:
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


def failed_result(spec: RunSpec, status: str, message: str, *, pid: int | None = None,
                  started_at: datetime | None = None,
                  wall_time_s: float | None = None) -> RunResult:
    """The row of a run that gave no result of its own (its worker died or was killed)."""
    import drifteval

    row = config_columns(spec)
    row.update(status=status, error=message, message=message, host=socket.gethostname(),
               worker_pid=pid, worker_core=None, worker_core_shared=None,
               started_at=started_at or datetime.now(timezone.utc), wall_time_s=wall_time_s,
               drifteval_version=drifteval.__version__)
    return RunResult(run_id=spec.run_id, row=row, trace=None)
