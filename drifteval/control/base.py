"""The controller protocol: what a controller is to drifteval (the one place it is documented).

A controller is built by a **factory** ``factory(scenario, **options) -> Controller``
(:mod:`drifteval.control.registry` says how a factory is named: a built-in name, an
entry point of the group ``drifteval.controllers``, or ``"package.module:factory"``):

- ``scenario`` is a :class:`drifteval.scenario.scenarios.Scenario`: the road, the friction the
  controller may assume (``scenario.friction.base_mu``; the ice is NOT known to it), the
  reference speed ``v_ref_mps``, the lane ``e_ref_m``, the control period and the car
  (``scenario.vehicle``, a :class:`drifteval.vehicle.params.VehicleParams`): the car the
  controller believes in, the true one unless a campaign's ``[belief]`` says otherwise
  (:mod:`drifteval.vehicle.belief`; ``init`` and ``device_policy`` get the same scenario, the
  plant drives the true car).
- ``options`` are the controller's options from a spec's ``[arms.X] options`` /
  ``[controller.NAME]`` table or ``drifteval simulate --option KEY=VALUE``. Declare them as
  ``factory.options = (Option(...), ...)`` (:mod:`drifteval.control.options`: type, default,
  range, doc) and drifteval checks every value before a run and lists them in
  ``drifteval controllers``; without a declaration they come from the factory's keyword
  parameters. ``factory.relative_cost`` (default 1) orders a campaign, longest runs first.
- the factory may raise ``ValueError`` for options it refuses; a campaign reports it before
  any run starts, naming the controller.

The controller object then has three methods (pure step functions; an MPC's OSQP object is the
one side-effecting part, kept inside its state at the edge):

- ``init(scenario) -> state``: once per run.
- ``step(state, meas) -> (command, state, info)``: every ``scenario.control_period_s``.
  ``meas`` is a :class:`Measurement`: perfect sensing as in the paper unless the scenario has
  a real loop (``scenario.loop``, :mod:`drifteval.scenario.loop`: then ``x_st``, ``x_plant``
  and ``u_applied`` carry the sensors' noise and bias, consistently), including, in scenarios
  with another car (S3), that car's state and accelerations (:class:`OtherMeasurement`, always
  perfect); controllers without obstacle awareness ignore ``meas.other``. ``command`` is a
  :class:`Command`: the plant input ``(6,)`` = ``[delta, tau_eng, tau_brake_fl, tau_brake_fr,
  tau_brake_rl, tau_brake_rr]`` (rad, N m at the wheels; engine >= 0, brakes <= 0) at the start
  and at the end of the coming control period; the plant ramps linearly between them
  (first-order hold; a zero-order hold when equal), clipped to the car's actuator limits.
  With a loop latency ``L`` the command acts from ``t + L`` instead, ramp and all (the plant
  keeps following the previous command until then), and the car's actuator lags and steering
  rate limit (``VehicleParams.steer_tau_s``, ``torque_tau_s``, ``steer_rate_limit_radps``)
  stand between the command and the plant input.
  ``info`` is a flat ``dict[str, float]`` of diagnostics: each key becomes a column of the
  trace (keys must be stable for a controller).
- ``summary(state) -> dict[str, float | str]``: per-run diagnostics; each key becomes a column
  of the campaign's result rows (e.g. ``esc_intervention_time_s``).

**Namespaces** (:mod:`drifteval.control.reports`): what a controller reports lives in its own
columns and can never replace the harness's. The optional attribute ``namespace`` (a
lower-case word or a tuple of them, default ``"ctl"``) names them: the key ``k`` becomes the
column ``<namespace>_k`` (the first word's), or stays ``k`` if it starts with ``<word>_`` for
one of the words (the built-ins declare ``"mpc"`` and ``("esc", "lk", "cc")``, so
``mpc_solve_ms_median`` and ``lk_delta_ff_rad`` keep their names; a plugin without a
declaration reporting ``gain`` gets ``ctl_gain``). Keys are letters, digits and ``_`` (columns
of at most 64 characters, unique ignoring case); summary values are numbers (bools count as
0/1) or strings, info values numbers; a key keeps its type from run to run within a campaign.
A run whose report breaks a rule is stored as ``error`` with a message naming the controller
and the key, without the controller's columns (its metrics stay).

A ``step`` that raises ends the run with status ``error`` and the exception in the row's
message (an exception with ``status = "solver_failed"`` ends it as ``solver_failed``); a
non-finite command is an ``error`` too. The campaign goes on with the other runs.

This protocol is a promise: controllers written against it keep working.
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
