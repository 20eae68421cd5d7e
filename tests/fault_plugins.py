"""Controllers that misbehave, for the fault-injection tests (tests/test_faults.py).

Each wraps the ESC baseline. The tests register them in the parent's controller table
(``drifteval.control.registry.CONTROLLERS``); the pool hands that table to its workers, which
import this module by its dotted name (the test process's ``sys.path`` goes to spawned workers).
"""

from __future__ import annotations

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
        marker = os.environ.get(DIE_ONCE_MARKER)
        if n != 20 or not marker:
            return
        try:
            fd = os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            return
        os.write(fd, str(os.getpid()).encode())
        os.close(fd)
        os.kill(os.getpid(), signal.SIGKILL)

    return _Wrapped(make_esc(scenario, **options), maybe_die)


make_sleepy.options = ()
make_esc_die_once.options = ()
