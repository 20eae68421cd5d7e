"""``--jobs 1``: the tasks run in this process (:class:`InlineRunner`), pinned to one core for the
duration like a worker. The time limit is a ``SIGALRM`` there (:class:`_Alarm`), which interrupts
Python code but not a call stuck in C, and only ever raises inside the task (a limit that passes
as the task ends, or one of a microsecond, cannot stop this process)."""

from __future__ import annotations

import os
import signal
import time
from datetime import datetime, timezone
from typing import Iterable

from drifteval.campaign.expand import RunSpec
from drifteval.campaign.pool.signals import StopRequest
from drifteval.campaign.pool.tasks import Deliver, RunTimeout, Tasks, failed_result, limit_text
from drifteval.campaign.pool.tasks import task_limit
from drifteval.campaign.runner import RunResult, pin_to_free_core, prepare_process, release_core
from drifteval.campaign.runner import run_task
from drifteval.campaign.store import TIMEOUT


class InlineRunner:
    """The tasks one after the other in this process, each under its limit when there is one
    and this is the main thread (where a ``SIGALRM`` can be handled)."""

    def __init__(self, run_timeout_s: float | None, stop: StopRequest) -> None:
        self.run_timeout_s = run_timeout_s
        self.stop = stop

    def run(self, specs: Iterable[RunSpec], deliver: Deliver) -> None:
        run_timeout_s = self.run_timeout_s
        pin_to_free_core()
        alarm = _Alarm() if run_timeout_s is not None and _can_alarm() else None
        if alarm is not None:
            prepare_process()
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
                               for spec in task]
                for i, (result, spec) in enumerate(zip(results, task)):
                    deliver(result, spec, len(task) - i)
                self.stop.check()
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
    (:func:`raise_timeout`) only inside the task (:func:`_in_limit` on the stack). An alarm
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
                raise_timeout(signum, frame)
            frame = frame.f_back

    def close(self) -> None:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, self.previous)


def _in_limit(task: list[RunSpec]) -> list[RunResult]:
    """The task under an :class:`_Alarm`: the only frame below which it raises."""
    return run_task(task, worker=False)


def raise_timeout(signum, frame):
    # Python drops an exception raised where it cannot propagate (a gc callback such as JAX's,
    # a __del__), and the run would then go on past its limit: the alarm repeats every 50 ms
    # until the caller has caught one and disarmed it.
    signal.setitimer(signal.ITIMER_REAL, 0.05)
    raise RunTimeout
