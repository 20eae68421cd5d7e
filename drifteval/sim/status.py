"""How a run ended: :class:`RunStatus`, every value a row's ``status`` column can hold.

The closed loop ends a run with one of :data:`CLOSED_LOOP` (a failure inside the run is a
status, not an exception); the campaign's pool adds the statuses of a run that gave no result
of its own (its worker died, or it ran past its limit). The members are ``str``: they compare
equal to, format as and serialise (JSON, Parquet) as their plain values, so a stored row holds
the same text as always. This module imports nothing, so that the commands that only read rows
(``status``, ``table``) can use it without starting JAX.
"""

from __future__ import annotations

import enum


class RunStatus(enum.StrEnum):
    OK = "ok"
    # the plant state became non-finite or left any physical range
    DIVERGED = "diverged"
    # the controller (or the other car's driver) raised or returned a non-finite command, its
    # report could not be stored, or the run could not be built
    ERROR = "error"
    # the controller raised an exception whose ``status`` is "solver_failed" (an MPC's solve it
    # cannot recover from)
    SOLVER_FAILED = "solver_failed"
    # the worker process died during the run (or its batch)
    WORKER_DIED = "worker_died"
    # no result within the run's (or its batch's) wall-clock limit
    TIMEOUT = "timeout"
    # the run never ran: the closed loop ended it before its first control period was over (it
    # started at its end, beyond its abort distance, inside the other car, or in a state the
    # plant cannot hold). A failure of the harness, never a result: every table leaves it out
    # and counts it with the lost runs.
    VOID = "void"


# The statuses the closed loop itself ends a run with, ``ok`` first.
CLOSED_LOOP = (RunStatus.OK, RunStatus.DIVERGED, RunStatus.ERROR, RunStatus.SOLVER_FAILED,
               RunStatus.VOID)
# The statuses of a run the pool lost: no row of its own came back.
LOST = (RunStatus.WORKER_DIED, RunStatus.TIMEOUT)
