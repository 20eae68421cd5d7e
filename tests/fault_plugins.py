"""Controllers that misbehave, for the fault-injection tests (tests/test_faults.py and
tests/test_esc_batch.py).

Each wraps the ESC baseline. The tests register them in the parent's controller table
(``drifteval.control.registry.CONTROLLERS``); the pool hands that table to its workers, which
import this module by its dotted name (the test process's ``sys.path`` goes to spawned workers).
"""

from __future__ import annotations

import multiprocessing
import os
import signal
import time

from drifteval.control.esc import make_esc

DIE_ONCE_MARKER = "DRIFTEVAL_TEST_DIE_ONCE"  # env: a path; the first run to take it dies


class _Wrapped:
    def __init__(self, inner, before_step) -> None:
        self.inner = inner
        self.name = inner.name
        self.before_step = before_step
        self.n_steps = 0

    def init(self, scenario):
        self.n_steps = 0
        return self.inner.init(scenario)

    def step(self, state, meas):
        self.n_steps += 1
        self.before_step(self.n_steps)
        return self.inner.step(state, meas)

    def summary(self, state):
        return self.inner.summary(state)


def make_host_esc(scenario=None, **options):
    """The ESC as a host-side controller (no device policy: one run per task)."""
    return _Wrapped(make_esc(scenario, **options), lambda n: None)


def make_sleepy(scenario=None, **options):
    """ESC whose third step never returns (a solver that hangs)."""

    def hang(n):
        if n == 3:
            time.sleep(3600.0)

    return _Wrapped(make_esc(scenario, **options), hang)


def make_esc_die_once(scenario=None, **options):
    """ESC, except that the first run (of all workers) to reach its 20th step while the file
    named by ``$DRIFTEVAL_TEST_DIE_ONCE`` does not exist creates it and SIGKILLs its own
    process: a worker killed mid-run, once; every other run is plain ESC."""

    def maybe_die(n):
        if n == 20:
            die_once()

    return _Wrapped(make_esc(scenario, **options), maybe_die)


def make_esc_die_in_worker(scenario=None, **options):
    """The plain ESC (so its runs go to the workers in batches, tests/test_esc_batch.py),
    except that its first build in a pool worker process while the file named by
    ``$DRIFTEVAL_TEST_DIE_ONCE`` does not exist creates that file and SIGKILLs the worker: a
    worker killed in the middle of a batch, once. The launcher builds it too (to find the batch
    key) and never dies."""
    if multiprocessing.current_process().name == "drifteval-worker":
        die_once()
    return make_esc(scenario, **options)


def die_once() -> None:
    """SIGKILL this process if it is the first to create the file named by
    ``$DRIFTEVAL_TEST_DIE_ONCE`` (with its pid in it); do nothing if that is unset or taken."""
    marker = os.environ.get(DIE_ONCE_MARKER)
    if not marker:
        return
    try:
        fd = os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
    except FileExistsError:
        return
    os.write(fd, str(os.getpid()).encode())
    os.close(fd)
    os.kill(os.getpid(), signal.SIGKILL)


make_sleepy.options = ()
make_esc_die_once.options = ()
make_esc_die_in_worker.options = ()
