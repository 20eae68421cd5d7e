"""One closed-loop run: scenario + double-track plant + controller.

The plant integrates at 1 ms (RK4, :mod:`drifteval.sim.plant`); the controller is called every
``scenario.control_period_s`` (default 20 ms) with perfect sensing (paper Sec. V): the true plant
state and its single-track image (:func:`drifteval.vehicle.double_track.to_single_track`: axle-
average wheel speeds, longitudinal load transfer, path coordinates of the CoM). Its command is
a ramp over the period (first-order hold), clipped to the actuator limits of ``params``.

A run ends when ``s`` reaches ``scenario.s_end_m`` (paper: 800 m), when ``|e|`` exceeds
``scenario.abort_lat_err_m`` (paper: 20 m; metric ``aborted``), or at ``scenario.time_limit_s``.
With another car (S3, ``scenario.other``) the closed loop integrates it alongside, with the same
plant and step, on its own friction map, driven by :class:`drifteval.sim.other_vehicle.HumanDriver`
(evaluated every control period too); the ego controller gets its state and derivative in
``Measurement.other``. The bodies are checked for overlap at every plant step
(:func:`drifteval.sim.metrics.rectangles_overlap`); the run stops at the first contact, with
status ``ok``, metric ``collided`` True and the message saying where (no contact mechanics is
modelled, so what would follow a crash means nothing).

It never raises for a failure during the run (a failure is a status, not an exception):

- ``diverged``: the plant state became non-finite or left any physical range;
- ``error``: the controller (or in S3 the other car's driver) raised, or returned a non-finite
  command;
- ``solver_failed``: the controller raised an exception whose ``status`` attribute is
  ``"solver_failed"`` (how an MPC reports a solve it cannot recover from).

Metrics (:mod:`drifteval.sim.metrics`) use every plant step. The trace keeps every
``trace_every``-th control instant plus the last one; a row holds, at time ``t_s``:

- path and pose: ``s_m, e_m, lat_err_m`` (= e - e_ref), ``X_m, Y_m, psi_rad, theta_rad``
  (body heading error), ``dphi_rad`` (velocity heading error);
- motion: ``V_mps, beta_rad, vx_mps, vy_mps, r_radps, dFz_x_N, dFz_y_N``,
  ``omega_fl_radps .. omega_rr_radps``;
- the input applied at that instant: ``delta_rad, tau_eng_Nm, tau_brake_fl_Nm .. _rr_Nm``;
- friction under each wheel ``mu_fl .. mu_rr``;
- the controller's info keys for the decision taken at that instant (which reaches the plant
  over the following period, so it shows in the inputs of the next control instant);
- with another car: its pose and motion ``other_X_m, other_Y_m, other_psi_rad, other_s_m,
  other_e_m, other_theta_rad, other_V_mps, other_beta_rad``, its driver's ``other_panic,
  other_delta_rad, other_brake_Nm`` (:data:`drifteval.sim.other_vehicle.INFO_KEYS`), and the gap
  between the two bodies ``clearance_m``.

How it runs: the cars are one stage, ``(params, env, x, u) -> x`` vmapped over a car axis (the
ego, and in S3 the other car), stepped one control period at a time by the period programs of
:mod:`drifteval.sim.period`, which also test the stop conditions at every plant step and update
the running metrics. Each car has a driver deciding its input every period (the run's
controller, or the other car's human driver). A controller that can run on the device
(``controller.device_policy()`` returns a pure JAX step, as the ESC's does:
:mod:`drifteval.control.esc_jax`) runs the whole run as one compiled loop
(:mod:`drifteval.sim.device_loop`), and :func:`run_batch` runs many such runs as one call. Any
other controller (a host-side Python object, a user's plugin) goes through the host loop
(:mod:`drifteval.sim.host_loop`): one jitted call per control period. This module chains them:
it checks the arguments, builds the controllers, picks each run's loop and groups the device
runs into batches. The initial state and limits are :mod:`drifteval.sim.start`'s, the outcome
and the trace's frame :mod:`drifteval.sim.outcome`'s, the trace files
:mod:`drifteval.sim.trace_io`'s, the statuses :mod:`drifteval.sim.status`'s.
"""

from __future__ import annotations

import time
from typing import Any

from drifteval._deprecation import warn_deprecated
from drifteval._jax import xla_on_callers_core
from drifteval._pytree import pack as _pack
from drifteval.control.base import Controller
from drifteval.scenario import loop_jax
from drifteval.scenario.scenarios import Scenario
from drifteval.sim import plant
from drifteval.sim.device_loop import run_device
from drifteval.sim.host_loop import run_host
from drifteval.sim.outcome import INPUT_COLUMNS, LOOP_COLUMNS, MU_COLUMNS, RunOutcome  # noqa: F401
from drifteval.sim.period import R_DIVERGED_RADPS, V_DIVERGED_MPS  # noqa: F401
from drifteval.sim.start import initial_input, initial_state, input_limits  # noqa: F401
from drifteval.sim.status import CLOSED_LOOP, RunStatus  # noqa: F401
from drifteval.sim.trace_io import (TRACE_EXTRA_KEY, TRACE_META_KEY,  # noqa: F401
                                    read_trace, write_trace)
from drifteval.vehicle.params import VehicleParams

# The statuses a run of this module ends with (drifteval.sim.status.RunStatus members).
STATUSES = CLOSED_LOOP
# Lanes of one batched device call (run_batch): the same compiled program for every batch, so a
# run's bits never depend on how runs were grouped. 16 (two AVX-512 vectors of doubles) keeps
# most of what batching gains per run, while a lone run, padded to a full batch, stays cheap; a
# run's results differ between lane counts by round-off only.
BATCH_LANES = 16


def run(
    scenario: Scenario,
    controller: str | Controller,
    *,
    trace_every: int = 5,
    params: VehicleParams | None = None,
    **controller_options: Any,
) -> RunOutcome:
    """Simulate ``controller`` (a controller reference, see
    :func:`drifteval.control.registry.make_controller`, or an object) on ``scenario``.

    The car is ``scenario.vehicle``; ``params``, deprecated, replaces it, as
    ``run(scenario.replace(vehicle=params), ...)`` does.
    ``trace_every``: keep every n-th control step in the trace (the default 5 keeps 10 instants
    a second at the default 20 ms period); 0 keeps only the first and last instants.
    ``controller_options`` go to the factory. Bad arguments raise; nothing after the start
    does.
    """
    if params is not None:
        warn_deprecated("run(params=...)", "run(scenario.replace(vehicle=params), ...)",
                        stacklevel=3)
    wall0 = time.perf_counter()
    scenario, ctrl = _prepare(scenario, controller, trace_every, params, controller_options)
    device = _device_policy(ctrl, scenario)
    with xla_on_callers_core():  # the loop's XLA calls stay on one core (no-op in a worker)
        if device is not None:
            return run_device([scenario], [device], trace_every, wall0, [ctrl])[0]
        return run_host(scenario, ctrl, trace_every, wall0)


def run_batch(
    scenarios: list[Scenario],
    controller: str | Controller,
    *,
    trace_every: int = 5,
    options: list[dict[str, Any]] | None = None,
    **controller_options: Any,
) -> list[RunOutcome]:
    """:func:`run` of ``controller`` on each scenario, in order; the runs whose controller can
    run on the device (the ESC) and that share a shape (road knots, control period, no other
    car) are simulated together, :data:`BATCH_LANES` at a time, as one vmapped call (the other
    runs one by one, as :func:`run`). A reference ``controller`` is built per scenario (each
    reads its own car), with ``controller_options``, or with ``options[i]`` for scenario ``i``
    (runs whose options differ only in numbers, e.g. ESC gains, still share a call). A
    batched run's ``wall_time_s`` is an equal share of its call's wall time among the call's
    runs (padding lanes excluded), so the wall times of a batch add up to the call's; its
    outcome's ``batch`` names the runs of its call.

    Reproducibility: a batched run's result depends only on its own scenario, never on the
    other runs of its batch or on its place in it (a last, partial batch is padded to
    :data:`BATCH_LANES`), so any grouping of the same runs gives the same bits. It agrees with
    :func:`run` (one lane, compiled apart) to round-off, not bit for bit: a campaign should run
    all its device runs through this function or none (``tests/test_perf_equivalence.py``)."""
    if options is not None and controller_options:
        raise TypeError("give the controller options either per run (options=) or for all")
    per_run = [controller_options] * len(scenarios) if options is None else list(options)
    if len(per_run) != len(scenarios):
        raise ValueError(f"{len(per_run)} option sets for {len(scenarios)} scenarios")
    prepared = [prepare(sc, controller, trace_every=trace_every, **dict(o))
                for sc, o in zip(scenarios, per_run)]
    return run_prepared(prepared, trace_every=trace_every)


def prepare(scenario: Scenario, controller: str | Controller, *, trace_every: int = 5,
            **controller_options: Any) -> tuple[Scenario, Controller]:
    """The checked scenario and the built controller of one run of :func:`run_batch` (raises
    for bad arguments, as :func:`run` does); the pair :func:`batch_key` and
    :func:`run_prepared` take."""
    return _prepare(scenario, controller, trace_every, None, dict(controller_options))


def batch_key(scenario: Scenario, ctrl: Controller) -> tuple | None:
    """The key under which :func:`run_prepared` simulates this run together with others (runs
    of equal keys share one vmapped call), or None if it runs alone on the host."""
    device = _device_policy(ctrl, scenario)
    return None if device is None else _device_key(scenario, device)


def _device_key(scenario: Scenario, device) -> tuple:
    """:func:`batch_key` of a run whose device policy ``(policy, data)`` is ``device``."""
    n_sub = round(scenario.control_period_s / plant.DT_PLANT_S)
    loop = loop_jax.loop_parts(scenario.loop, scenario.vehicle.ideal_actuators, n_sub)
    key = (device[0], len(scenario.road.knots_s), n_sub, _pack(device[1])[1])
    return key if loop is None else (*key, loop[0])


def run_prepared(prepared: list[tuple[Scenario, Controller]], *,
                 trace_every: int = 5) -> list[RunOutcome]:
    """:func:`run_batch` of runs :func:`prepare` made: host runs one by one, in order, device
    runs grouped by :func:`batch_key`, :data:`BATCH_LANES` (padded) at a time. Each outcome's
    ``batch`` is the positions in ``prepared`` of the runs simulated in its call (``(i,)`` for
    a host run), its ``wall_time_s`` its share of that call's wall time."""
    with xla_on_callers_core():  # as in run()
        return _run_prepared(prepared, trace_every)


def _run_prepared(prepared: list[tuple[Scenario, Controller]],
                  trace_every: int) -> list[RunOutcome]:
    outcomes: list[RunOutcome | None] = [None] * len(prepared)
    devices: dict[int, Any] = {}  # each device run's (policy, data), built once
    groups: dict[tuple, list[int]] = {}
    for i, (sc, ctrl) in enumerate(prepared):
        device = _device_policy(ctrl, sc)
        if device is None:
            outcomes[i] = run_host(sc, ctrl, trace_every, time.perf_counter())
            outcomes[i].batch = (i,)
            continue
        devices[i] = device
        groups.setdefault(_device_key(sc, device), []).append(i)
    for members in groups.values():
        for start in range(0, len(members), BATCH_LANES):
            chunk = members[start : start + BATCH_LANES]
            lanes = chunk + [chunk[0]] * (BATCH_LANES - len(chunk))  # padding, discarded
            batch = run_device([prepared[i][0] for i in lanes], [devices[i] for i in lanes],
                                trace_every, time.perf_counter(), [prepared[i][1] for i in lanes],
                                n_runs=len(chunk))
            for i, out in zip(chunk, batch):
                out.batch = tuple(chunk)
                outcomes[i] = out
    return outcomes  # type: ignore[return-value]


def _prepare(scenario, controller, trace_every, params, controller_options):
    if not isinstance(scenario, Scenario):
        raise TypeError(f"scenario must be a Scenario, got {type(scenario).__name__}")
    if params is not None and params != scenario.vehicle:
        scenario = scenario.replace(vehicle=params)
    if int(trace_every) != trace_every or trace_every < 0:
        raise ValueError(f"trace_every must be an integer >= 0, got {trace_every!r}")
    if isinstance(controller, str):
        from drifteval.control.registry import make_controller

        # the factory reads the car the controller believes in (the true one without a belief)
        ctrl = make_controller(controller, scenario.controller_view(), **controller_options)
    else:
        if controller_options:
            raise TypeError("controller options are only accepted with a controller name")
        ctrl = controller
    return scenario, ctrl


def _device_policy(ctrl, scenario: Scenario):
    """``(policy, data)`` if ``ctrl`` offers a pure JAX step for this scenario, else None."""
    offer = getattr(ctrl, "device_policy", None)
    if offer is None or scenario.other is not None:  # S3: the other car's driver is host-side
        return None
    return offer(scenario.controller_view())
