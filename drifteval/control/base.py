"""What every controller looks like to the closed loop.

A controller is ``init(scenario) -> state`` and ``step(state, meas) -> (command, state, info)``
(style.md, pure step functions; the MPC's OSQP object is the one side-effecting part, kept
inside its state at the edge).

- ``meas`` is a :class:`Measurement`: perfect sensing as in the paper, including, in scenarios
  with another car (S3), that car's state and accelerations (:class:`OtherMeasurement`);
  controllers without obstacle awareness ignore ``meas.other``.
- ``command`` is a :class:`Command`: the plant input ``(6,)`` = ``[delta, tau_eng, tau_brake_fl,
  tau_brake_fr, tau_brake_rl, tau_brake_rr]`` at the start and at the end of the coming control
  period; the plant ramps linearly between them (first-order hold; a zero-order hold when equal).
- ``info`` is a flat ``dict[str, float]`` of diagnostics for the trace (e.g. ``esc_active``,
  ``mpc_solve_ms``); keys are stable for a controller.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np


@dataclass(frozen=True)
class OtherMeasurement:
    """Another car as perfectly sensed (paper Sec. V-C: its position, velocity and, for the
    constant-acceleration prediction, its accelerations), in the ego's road frame."""

    x_plant: np.ndarray  # (15,) its double-track plant state (same order as the ego's)
    xdot: np.ndarray  # (15,) the time derivative of that state now (accelerations, yaw accel.)


@dataclass(frozen=True)
class Measurement:
    t: float  # s since the start of the run
    x_st: np.ndarray  # (9,) single-track state [r, beta, V, dFz, omega_f, omega_r, s, dphi, e]
    x_plant: np.ndarray  # (15,) full plant state (for controllers that need wheel speeds etc.)
    u_applied: np.ndarray  # (6,) plant input at this instant (end of the previous command)
    other: OtherMeasurement | None = None  # another car on the road (S3); None: alone


@dataclass(frozen=True)
class Command:
    u_start: np.ndarray  # (6,)
    u_end: np.ndarray  # (6,)


class Controller(Protocol):
    name: str

    def init(self, scenario: Any) -> Any: ...

    def step(self, state: Any, meas: Measurement) -> tuple[Command, Any, dict[str, float]]: ...

    def summary(self, state: Any) -> dict[str, float]:
        """Per-run diagnostics for the result row (e.g. ``esc_intervention_time_s``)."""
        ...
