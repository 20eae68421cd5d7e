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

How it runs (issue 14): the cars are one stage, ``(params, env, x, u) -> x`` vmapped over a car
axis (the ego, and in S3 the other car), and each car has a driver deciding its input every
period (the run's controller, or the other car's human driver: the same loop serves both);
one jitted call per control period (:func:`_period`)
integrates them, tests the stop conditions at every plant step and updates the running metrics
(:mod:`drifteval.sim.metrics`, ``ACC_FIELDS``); only the states the controller needs cross to
the host, packed in one vector, and the trace is built from arrays at the end. A controller
that can run on the device (``controller.device_policy()`` returns a pure JAX step, as the
ESC's does: :mod:`drifteval.control.esc_jax`) runs the whole run as one compiled loop
(:func:`_device_run`), and :func:`run_batch` runs many such runs as one call. Any other
controller (a host-side Python object, a user's plugin) goes through the per-period path.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from functools import lru_cache, partial
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd

from drifteval._io import atomic_write, json_safe
from drifteval._jax import xla_on_callers_core
from drifteval._precompiled import precompiled
from drifteval._pytree import SMALL_DOUBLES as _SMALL_DOUBLES  # noqa: F401 (tests)
from drifteval._pytree import pack as _pack
from drifteval._pytree import pack_small as _pack_small
from drifteval._pytree import unpack as _unpack
from drifteval._pytree import unpack_small as _unpack_small
from drifteval.control import reports
from drifteval.control.base import Controller, Measurement, OtherMeasurement
from drifteval.scenario import loop_jax
from drifteval.scenario.scenarios import Scenario
from drifteval.sim import metrics as run_metrics
from drifteval.sim import other_vehicle, plant
from drifteval.vehicle import actuators
from drifteval.vehicle import double_track as dt
from drifteval.vehicle import single_track
from drifteval.vehicle.params import VehicleParams

STATUSES = ("ok", "diverged", "error", "solver_failed")
# Beyond these the state is a numerical blow-up, not a car (|V| is ~3x the top speed).
V_DIVERGED_MPS = 100.0
R_DIVERGED_RADPS = 20.0
TRACE_META_KEY = b"drifteval.scenario"
TRACE_EXTRA_KEY = b"drifteval.run"

_STATE_COLUMNS = (
    ("X_m", dt.IX), ("Y_m", dt.IY), ("psi_rad", dt.IPSI), ("theta_rad", dt.ITHETA),
    ("vx_mps", dt.IVX), ("vy_mps", dt.IVY), ("r_radps", dt.IR),
    ("dFz_x_N", dt.IDFZX), ("dFz_y_N", dt.IDFZY),
    ("omega_fl_radps", 8), ("omega_fr_radps", 9), ("omega_rl_radps", 10), ("omega_rr_radps", 11),
)  # fmt: skip
INPUT_COLUMNS = ("delta_rad", "tau_eng_Nm", "tau_brake_fl_Nm", "tau_brake_fr_Nm",
                 "tau_brake_rl_Nm", "tau_brake_rr_Nm")  # fmt: skip
MU_COLUMNS = ("mu_fl", "mu_fr", "mu_rl", "mu_rr")

# Why a period ended early (the event codes of _integrate).
_RUNNING, _DIVERGED_EGO, _DIVERGED_OTHER, _DONE, _HIT = 0, 1, 2, 3, 4
# How a device run ended (its lane status).
_END_RUNNING, _END_EVENT, _END_TIME, _END_NONFINITE = 0, 1, 2, 3
# Lanes of one batched device call (run_batch): the same compiled program for every batch, so a
# run's bits never depend on how runs were grouped. CPU per 800 m ESC run at 25 m/s in a full
# batch (issue 14): 42-44 ms at 8 lanes, 34-35 at 16 (every thread on one core, six processes);
# in one process with the calling thread alone pinned, 117 at 1 lane, 64 at 4, 32 at 24 lanes
# and at 32, 29 at 64. 16 (two AVX-512 vectors of doubles) keeps most of the gain, while a lone run,
# padded to a full batch, costs 0.55 s instead of 0.35 s at 8 lanes or 1 s at 32. A run's
# results differ between 8 and 16 lanes by round-off only (1e-13 relative).
BATCH_LANES = 16
_LIMITS = ("s_end_m", "abort_lat_err_m", "e_ref_m", "left_edge_m", "right_edge_m")
_NX, _NU, _NACC = dt.NX, dt.NU, run_metrics.N_ACC


@dataclass
class RunOutcome:
    status: str  # one of STATUSES
    message: str  # why the run ended (always set)
    metrics: dict[str, Any]  # metrics.METRIC_COLUMNS plus the controller's summary keys
    trace: pd.DataFrame  # down-sampled time history, columns in the module docstring
    # The controller's state after the run (for benchmarks and diagnostics; not serialised).
    final_state: Any = field(default=None, repr=False, compare=False)


# -- the stage and the period (device) -------------------------------------------------------------


def _diverged_jax(x):
    """Whether plant states ``x: (..., 15)`` are a numerical blow-up, ``(...)``."""
    bad = ~jnp.all(jnp.isfinite(x), axis=-1)
    bad |= jnp.hypot(x[..., dt.IVX], x[..., dt.IVY]) > V_DIVERGED_MPS
    return bad | (jnp.abs(x[..., dt.IR]) > R_DIVERGED_RADPS)


_CAR_AXES = plant.Env(None, None, 0)  # cars share the road, each has its own friction


def _gap(p: VehicleParams, x):
    """Body clearance and overlap of the two cars ``x: (2, 15)``."""
    return run_metrics.rectangle_clearance_jax(run_metrics.body_rectangle_jax(x[0], p),
                                               run_metrics.body_rectangle_jax(x[1], p))  # fmt: skip


def _integrate(p: VehicleParams, envs: plant.Env, lim, x, u0, u1, acc, n_steps: int,
               loop=None):  # fmt: skip
    """One control period of every car: ``x, u0, u1: (C, 15), (C, 6), (C, 6)`` (C = 1, or 2 with
    the other car), ``acc: (N_ACC,)`` the ego's running metrics, ``lim`` = :data:`_LIMITS`.

    Steps until the first event (a car diverged, the ego reached ``s_end`` or the abort bound,
    the bodies touch); the metrics take every state up to it (a diverged state excluded).
    Returns ``(x_stop (C, 15), code, i_stop, acc)``: the last state taken, the event code
    (``_RUNNING`` if none), the 0-based step of the event.

    ``loop``: None for the ideal loop (each car's input its command's ramp), else
    :class:`_LoopPeriod`: the ego's input then comes from the command queue and the actuators
    (:mod:`drifteval.scenario.loop_jax`), and the result has two more entries, the ego's
    actuator state after the period and its input at the end of the last step taken ``(6,)``."""
    n_cars = x.shape[0]
    if loop is None:
        step = jax.vmap(partial(plant.step, p), in_axes=(_CAR_AXES, 0, 0, 0, None, None))
    else:
        step3 = jax.vmap(partial(plant.step3, p), in_axes=(_CAR_AXES, 0, 0, 0, 0))

    def body(carry, k):
        x, alive, acc, x_stop, code, i_stop = carry[:6]
        if loop is None:
            x = step(envs, x, u0, u1, k, n_steps)
        else:
            a, u_stop = carry[6:]
            ua, uh, ub, a = _loop_inputs(p, loop, a, u0, u1, k, n_steps)
            x = step3(envs, x, ua, uh, ub)
        bad_car = _diverged_jax(x)
        bad = jnp.any(bad_car)
        ego = x[0]
        done = (ego[dt.IS] >= lim[0]) | (jnp.abs(ego[dt.IE]) > lim[1])
        gap, hit = _gap(p, x) if n_cars == 2 else (None, False)
        take = alive & ~bad
        acc = jnp.where(take, run_metrics.accumulate(acc, ego, lim[2:], p, gap), acc)
        x_stop = jnp.where(take, x, x_stop)
        event = alive & (bad | done | hit)
        which = jnp.where(bad_car[-1] & (n_cars == 2), _DIVERGED_OTHER, _DIVERGED_EGO)
        code = jnp.where(event, jnp.where(bad, which, jnp.where(hit, _HIT, _DONE)), code)
        i_stop = jnp.where(event, k, i_stop)
        out = (x, alive & ~event, acc, x_stop, code, i_stop)
        if loop is not None:
            out += (a, jnp.where(take, ub[0], u_stop))
        return out, None

    carry = (x, jnp.asarray(True), acc, x, jnp.asarray(_RUNNING), jnp.asarray(0.0))
    if loop is not None:
        carry += (loop.a, loop.a)
    steps = jnp.arange(n_steps, dtype=jnp.float64)
    final = jax.lax.scan(body, carry, steps)[0]
    _, _, acc, x_stop, code, i_stop = final[:6]
    return (x_stop, code, i_stop, acc) + tuple(final[6:])


class _LoopPeriod(NamedTuple):
    """The ego's loop over one period: its static and numeric parts, the command queue (with
    this period's command pushed), its actuator state at the start (the applied input ``(6,)``)
    and the global plant step of the period's start."""

    static: loop_jax.LoopStatic
    data: loop_jax.LoopData
    queue: loop_jax.Queue | None
    a: jax.Array
    g0: jax.Array


def _loop_inputs(p: VehicleParams, loop: _LoopPeriod, a, u0, u1, k, n_steps: int):
    """Every car's input at the start, middle and end of plant step ``k`` of the period, each
    ``(C, 6)``, and the ego's actuator state after it: the other car follows its ramp; the ego
    its command (the queue's acting one, or this period's ramp without a queue) through its
    actuators."""
    ramp = [u0 + f / n_steps * (u1 - u0) for f in (k, k + 0.5, k + 1.0)]
    if loop.static.queue:
        cmd = loop_jax.command_on_step(loop.static, loop.queue, loop.g0 + k)
    else:
        cmd = tuple(r[0] for r in ramp)
    if loop.static.actuators:
        a_next = actuators.follow(p, a, cmd[0], cmd[2], plant.DT_PLANT_S)
        ego = (a, 0.5 * (a + a_next), a_next)
    else:
        a_next, ego = cmd[2], cmd
    return (*(r.at[0].set(e) for r, e in zip(ramp, ego)), a_next)


def _sensed(p: VehicleParams, envs: plant.Env, x, u_other):
    """What the host needs at the cars' states ``x: (C, 15)``: the ego's single-track state
    ``(9,)``, every car's wheel frictions ``(C*4,)`` and, with another car, its state
    derivative ``(15,)`` under its input ``u_other`` (the sensed accelerations)."""
    mu = jax.vmap(partial(plant.wheel_mu, p), in_axes=(_CAR_AXES, 0))(envs, x)
    parts = [dt.to_single_track(p, x[0]), mu.reshape(-1)]
    if x.shape[0] == 2:
        env_o = plant.Env(envs.knots_s, envs.knots_kappa,
                          jax.tree_util.tree_map(lambda a: a[1], envs.friction))  # fmt: skip
        parts.append(dt.derivative(p, x[1], u_other, plant.kappa_at(env_o, x[1, dt.IS]), mu[1]))
    return jnp.concatenate(parts)


@precompiled(static_argnames=("layout", "n_steps"))
def _period(data, inp, layout, n_steps: int):
    """One control period, one dispatch: ``data`` = ``(params, envs, lim)`` in small vectors
    (:func:`_pack_small`), ``inp`` = ``[x (C*15), u0 (C*6), u1 (C*6), acc (N_ACC)]``. Returns
    two small vectors, ``[x_stop (C*15), code, i_stop]`` and ``[sensed (:func:`_sensed`), acc]``
    (in one, S3's would be 73 doubles: too large for XLA to run the program inline)."""
    p, envs, lim = _unpack_small(data, layout)
    n_cars = envs.friction.base_mu.shape[0]
    x = inp[: n_cars * _NX].reshape(n_cars, _NX)
    u = inp[n_cars * _NX : n_cars * (_NX + 2 * _NU)].reshape(2, n_cars, _NU)
    acc = inp[n_cars * (_NX + 2 * _NU) :]
    x_stop, code, i_stop, acc = _integrate(p, envs, lim, x, u[0], u[1], acc, n_steps)
    sensed = _sensed(p, envs, x_stop, u[1, -1])
    return (jnp.concatenate([x_stop.reshape(-1), jnp.stack([code, i_stop])]),
            jnp.concatenate([sensed, acc]))  # fmt: skip


@precompiled(static_argnames=("layout",))
def _start(data, x, u_other, layout):
    """At the initial states ``x: (C, 15)``: ``[sensed, acc]`` (see :func:`_period`)."""
    p, envs, lim = _unpack_small(data, layout)
    gap = _gap(p, x)[0] if x.shape[0] == 2 else None
    acc = run_metrics.init_accumulators(x[0], lim[2:], p, gap)
    return jnp.concatenate([_sensed(p, envs, x, u_other), acc])


# -- the real loop's period (latency, jitter, sensing, actuators: drifteval.scenario.loop) --------


def _split_loop_state(static: loop_jax.LoopStatic, vec):
    q = static.queue
    if not q:
        return None, vec[-_NU:]
    queue = loop_jax.Queue(vec[:q], vec[q : 2 * q], vec[2 * q : 2 * q + q * _NU].reshape(q, _NU),
                           vec[2 * q + q * _NU : 2 * q * (1 + _NU)].reshape(q, _NU))  # fmt: skip
    return queue, vec[-_NU:]


@precompiled(static_argnames=("layout", "n_steps", "static"))
def _period_loop(data, inp, lin, layout, n_steps: int, static: loop_jax.LoopStatic):
    """:func:`_period` with the ego's real loop: ``data`` also holds the loop's numbers, ``lin``
    = ``[loop state (:func:`_loop_state_jax`), k]`` with ``k`` the control step whose command
    ``inp`` carries. Returns :func:`_period`'s two vectors, the new loop state and ``[x_plant,
    x_st, u_applied]`` as the controller measures them at the period's end (control step
    ``k + 1``), followed by the ego's input at the end of the last step taken and at the
    period's start ``(6,)`` each."""
    p, envs, lim, ldata = _unpack_small(data, layout)
    n_cars = envs.friction.base_mu.shape[0]
    x = inp[: n_cars * _NX].reshape(n_cars, _NX)
    u = inp[n_cars * _NX : n_cars * (_NX + 2 * _NU)].reshape(2, n_cars, _NU)
    acc = inp[n_cars * (_NX + 2 * _NU) :]
    k = lin[-1]
    queue, a = _split_loop_state(static, lin[:-1])
    if queue is not None:
        queue = loop_jax.push(static, ldata, queue, k, u[0, 0], u[1, 0])
    loop = _LoopPeriod(static, ldata, queue, a, k * n_steps)
    u_now = _loop_inputs(p, loop, a, u[0], u[1], 0.0, n_steps)[0][0]
    x_stop, code, i_stop, acc, a, u_stop = _integrate(p, envs, lim, x, u[0], u[1], acc, n_steps,
                                                      loop)  # fmt: skip
    sensed = _sensed(p, envs, x_stop, u[1, -1])
    meas = loop_jax.measure(static, ldata, p, x_stop[0], u_stop, k + 1)
    return (jnp.concatenate([x_stop.reshape(-1), jnp.stack([code, i_stop])]),
            jnp.concatenate([sensed, acc]), _loop_state_jax(queue, a),
            jnp.concatenate([*meas, u_stop, u_now]))  # fmt: skip


def _loop_state_jax(queue, a):
    parts = [] if queue is None else [jnp.ravel(leaf) for leaf in queue]
    return jnp.concatenate([*parts, a])


@precompiled(static_argnames=("layout", "static"))
def _start_loop(data, x, u, layout, static: loop_jax.LoopStatic):
    """:func:`_start` with the ego's real loop (``u: (C, 6)`` the initial inputs): ``[sensed,
    acc]`` and the ego's measurement at control step 0, ``[x_plant, x_st, u_applied]``."""
    p, envs, lim, ldata = _unpack_small(data, layout)
    gap = _gap(p, x)[0] if x.shape[0] == 2 else None
    acc = run_metrics.init_accumulators(x[0], lim[2:], p, gap)
    meas = loop_jax.measure(static, ldata, p, x[0], u[0], 0)
    return jnp.concatenate([_sensed(p, envs, x, u[-1]), acc]), jnp.concatenate(meas)


def initial_state(scenario: Scenario, params: VehicleParams | None = None) -> np.ndarray:
    """Plant state ``(15,)``: centred at ``e_ref_m`` at ``s0_m``, heading along the road at the
    initial speed, wheels rolling without slip, no load transfer. ``params``: None = the
    scenario's car."""
    params = scenario.vehicle if params is None else params
    key = (params, scenario.road, scenario.initial_speed_mps, scenario.e_ref_m, scenario.s0_m)
    try:
        x0 = _initial_state(*key)
    except TypeError:  # unhashable (a car with array fields): not memoised
        x0 = _initial_state.__wrapped__(*key)
    return x0.copy()


@lru_cache(maxsize=256)
def _initial_state(params: VehicleParams, road, v0: float, e_ref: float, s0: float) -> np.ndarray:
    """:func:`initial_state`, memoised (a dozen eager JAX operations, ~12 ms; every run of a
    campaign at one speed with one car starts from the same state). Read-only: copy it."""
    x_st = single_track.steady_state(params, v0, e=e_ref, s=s0)
    X0, Y0 = road.frenet_to_xy(s0, e_ref)
    psi0 = float(road.heading(s0))
    x0 = np.asarray(dt.from_single_track(params, x_st, float(X0), float(Y0), psi0), dtype=float)
    x0.setflags(write=False)
    return x0


def initial_input(scenario: Scenario, params: VehicleParams | None = None) -> np.ndarray:
    """Plant input ``(6,)`` applied before the first command: straight wheels, engine torque
    balancing the drag at the initial speed (cruising)."""
    params = scenario.vehicle if params is None else params
    v0 = scenario.initial_speed_mps
    u = np.zeros(dt.NU)
    u[1] = min(-single_track.drag_force(params, v0, np) * params.R_r, params.tau_eng_max)
    return u


def input_limits(params: VehicleParams) -> tuple[np.ndarray, np.ndarray]:
    """Per-component plant input bounds ``(lo, hi)``, each ``(6,)`` (brakes per wheel = half
    the axle limit)."""
    bf, br = 0.5 * params.tau_brake_f_max, 0.5 * params.tau_brake_r_max
    lo = np.array([-params.delta_max, 0.0, -bf, -bf, -br, -br])
    hi = np.array([params.delta_max, params.tau_eng_max, 0.0, 0.0, 0.0, 0.0])
    return lo, hi




def _input_limits_jax(params: VehicleParams):
    bf, br = 0.5 * params.tau_brake_f_max, 0.5 * params.tau_brake_r_max
    zero = 0.0 * bf
    lo = jnp.stack([-params.delta_max, zero, -bf, -bf, -br, -br])
    hi = jnp.stack([params.delta_max, params.tau_eng_max, zero, zero, zero, zero])
    return lo, hi


def _limits(scenario: Scenario) -> np.ndarray:
    """``lim`` of :func:`_integrate` (order :data:`_LIMITS`)."""
    road = scenario.road
    return np.array([scenario.s_end_m, scenario.abort_lat_err_m, scenario.e_ref_m,
                     road.left_edge_m, road.right_edge_m], dtype=float)  # fmt: skip


def _car_envs(scenario: Scenario) -> plant.Env:
    """The cars' environments, friction stacked on a leading car axis (the ego first)."""
    frictions = [scenario.friction]
    if scenario.other is not None:
        frictions.append(scenario.other.friction(scenario.friction.base_mu))
    envs = [plant.make_env(scenario.road, f, e_ref_m=scenario.e_ref_m) for f in frictions]
    stacked = jax.tree_util.tree_map(lambda *a: np.stack([np.asarray(x) for x in a]),
                                     *[e.friction for e in envs])  # fmt: skip
    return plant.Env(np.asarray(envs[0].knots_s), np.asarray(envs[0].knots_kappa), stacked)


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

    The car is ``scenario.vehicle``; ``params`` (kept for callers of the earlier signature)
    replaces it, as ``scenario.replace(vehicle=params)`` would. ``trace_every``: keep every n-th
    control step in the trace (5 -> 10 Hz at 20 ms); 0 keeps only the first and last instants.
    ``controller_options`` go to the factory (with ``params``, the car, unless given). Bad
    arguments raise; nothing after the start does.
    """
    wall0 = time.perf_counter()
    scenario, ctrl = _prepare(scenario, controller, trace_every, params, controller_options)
    device = _device_policy(ctrl, scenario)
    with xla_on_callers_core():  # the loop's XLA calls stay on one core (no-op in a worker)
        if device is not None:
            return _run_device([scenario], [device], trace_every, wall0, [ctrl])[0]
        return _run_host(scenario, ctrl, trace_every, wall0)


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
    (runs whose options differ only in numbers, e.g. ESC gains, still share a call);
    ``wall_time_s`` is the batch's wall time shared among its runs.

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
                for sc, o in zip(scenarios, per_run)]  # fmt: skip
    return run_prepared(prepared, trace_every=trace_every)


def prepare(scenario: Scenario, controller: str | Controller, *, trace_every: int = 5,
            **controller_options: Any) -> tuple[Scenario, Controller]:  # fmt: skip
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
                 trace_every: int = 5) -> list[RunOutcome]:  # fmt: skip
    """:func:`run_batch` of runs :func:`prepare` made: host runs one by one, in order, device
    runs grouped by :func:`batch_key`, :data:`BATCH_LANES` (padded) at a time."""
    with xla_on_callers_core():  # as in run()
        return _run_prepared(prepared, trace_every)


def _run_prepared(prepared: list[tuple[Scenario, Controller]],
                  trace_every: int) -> list[RunOutcome]:  # fmt: skip
    outcomes: list[RunOutcome | None] = [None] * len(prepared)
    devices: dict[int, Any] = {}  # each device run's (policy, data), built once
    groups: dict[tuple, list[int]] = {}
    for i, (sc, ctrl) in enumerate(prepared):
        device = _device_policy(ctrl, sc)
        if device is None:
            outcomes[i] = _run_host(sc, ctrl, trace_every, time.perf_counter())
            continue
        devices[i] = device
        groups.setdefault(_device_key(sc, device), []).append(i)
    for members in groups.values():
        for start in range(0, len(members), BATCH_LANES):
            chunk = members[start : start + BATCH_LANES]
            lanes = chunk + [chunk[0]] * (BATCH_LANES - len(chunk))  # padding, discarded
            t0 = time.perf_counter()
            batch = _run_device([prepared[i][0] for i in lanes], [devices[i] for i in lanes],
                                trace_every, t0, [prepared[i][1] for i in lanes])  # fmt: skip
            for i, out in zip(chunk, batch):
                out.metrics["wall_time_s"] *= BATCH_LANES / len(chunk)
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

        ctrl = make_controller(controller, scenario, **controller_options)  # reads the car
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
    return offer(scenario)


# -- host-side controllers: one jitted period per control step -------------------------------------


class _Rows:
    """The trace's control instants, kept as arrays of states (rows built at the end)."""

    def __init__(self) -> None:
        self.t, self.x, self.x_st, self.u, self.mu = [], [], [], [], []
        self.info, self.x_o, self.info_o, self.loop = [], [], [], []

    def add(self, t: float, cars: "_Cars", u, infos: list[dict[str, float]],
            command=None) -> None:  # fmt: skip
        """The instant ``t``: every car's state, the ego's input ``u`` and each driver's info;
        in a real loop (``command``: the ego's command ``(6,)`` decided now) the command and
        what the controller measured (:data:`LOOP_COLUMNS`)."""
        if command is not None:
            self.loop.append(_loop_columns(command, cars))
        self.t.append(t)
        self.x.append(cars.x[0])
        self.x_st.append(cars.x_st)
        self.u.append(u)
        self.mu.append(cars.mu[0])
        self.info.append(dict(infos[0]))  # converted, and checked, once at the end
        if cars.n == 2:
            self.x_o.append(cars.x[1])
            self.info_o.append({key: float(infos[1].get(key, np.nan))
                                for key in other_vehicle.INFO_KEYS})  # fmt: skip


# The trace columns of a run with a real loop: the command decided at the instant (its end value,
# which acts latency_s later) and the measured single-track channels the controller saw.
LOOP_COLUMNS = tuple(f"cmd_{name}" for name in INPUT_COLUMNS) + (
    "meas_beta_rad", "meas_r_radps", "meas_V_mps", "meas_e_m", "meas_dphi_rad", "meas_s_m")
_MEAS_INDEX = (single_track.IBETA, single_track.IR, single_track.IV, single_track.IE,
               single_track.IDPHI, single_track.IS)  # fmt: skip


def _loop_columns(command, cars: "_Cars") -> dict[str, float]:
    x_st = cars.x_st if cars.meas_x_st is None else cars.meas_x_st
    values = [*np.asarray(command, dtype=float), *(x_st[i] for i in _MEAS_INDEX)]
    return dict(zip(LOOP_COLUMNS, map(float, values)))


class _ControllerDriver:
    """The run's controller as the ego car's driver: ``decide(t, cars)`` builds its
    :class:`~drifteval.control.base.Measurement` from the cars and returns ``(command, info)``
    (the command as the controller gave it: the loop checks it)."""

    what = "controller"

    def __init__(self, ctrl: Controller, scenario: Scenario) -> None:
        self.ctrl, self.state = ctrl, ctrl.init(scenario)

    def decide(self, t: float, cars: "_Cars"):
        other = None if cars.n == 1 else OtherMeasurement(x_plant=cars.x[1], xdot=cars.xdot_other)
        if cars.meas_x is None:  # perfect sensing
            meas = Measurement(t=t, x_st=cars.x_st, x_plant=cars.x[0], u_applied=cars.u[0],
                               other=other)  # fmt: skip
        else:
            meas = Measurement(t=t, x_st=cars.meas_x_st, x_plant=cars.meas_x,
                               u_applied=cars.meas_u, other=other)  # fmt: skip
        cmd, self.state, info = self.ctrl.step(self.state, meas)
        return cmd, info


class _OtherDriver:
    """The other car's human driver (:class:`~drifteval.sim.other_vehicle.HumanDriver`)."""

    what = "other car's driver"

    def __init__(self, scenario: Scenario, params: VehicleParams) -> None:
        self.driver = other_vehicle.HumanDriver(scenario, params)
        self.state = self.driver.init()

    def decide(self, t: float, cars: "_Cars"):
        cmd, self.state, info = self.driver.step(self.state, t, cars.x[1], cars.mu[1], cars.u[1])
        return cmd, info


@dataclass
class _Cars:
    """The host's view of every car, the ego first (car axis 0, as :func:`_period`'s): plant
    states ``x: (C, 15)``, applied inputs ``u: (C, 6)``, wheel frictions ``mu: (C, 4)``, the
    ego's single-track state and, with another car, that car's state derivative."""

    x: np.ndarray
    u: np.ndarray
    x_st: np.ndarray | None = None
    mu: np.ndarray | None = None
    xdot_other: np.ndarray | None = None
    # What the ego's controller measures in a real loop (None: the true state, perfect sensing).
    meas_x: np.ndarray | None = None
    meas_x_st: np.ndarray | None = None
    meas_u: np.ndarray | None = None

    @property
    def n(self) -> int:
        return self.x.shape[0]

    def sense(self, sensed: np.ndarray) -> None:
        """Take :func:`_sensed`'s vector: ``[x_st (9), mu (C*4), xdot of the other car (15)]``."""
        n_mu = 4 * self.n
        self.x_st, self.mu = sensed[:9], sensed[9 : 9 + n_mu].reshape(self.n, 4)
        self.xdot_other = sensed[9 + n_mu :] if self.n == 2 else None

    def measured(self, meas: np.ndarray) -> None:
        """Take a real loop's measurement ``[x_plant (15), x_st (9), u_applied (6)]``."""
        self.meas_x, self.meas_x_st = meas[:_NX], meas[_NX : _NX + 9]
        self.meas_u = meas[_NX + 9 : _NX + 9 + _NU]


def _run_host(scenario: Scenario, ctrl, trace_every: int, wall0: float) -> RunOutcome:
    """The per-period path: each period every car's driver decides on the host (the run's
    controller for the ego; in S3 the other car's human driver), then one jitted call
    (:func:`_period`) integrates all cars as one stage."""
    params = scenario.vehicle
    n_sub = int(round(scenario.control_period_s / plant.DT_PLANT_S))
    dt_period = plant.DT_PLANT_S * n_sub  # as t + DT * arange(1, n + 1)[-1]
    lo, hi = input_limits(params)
    t_limit = scenario.time_limit_s
    loop = loop_jax.loop_parts(scenario.loop, params.ideal_actuators, n_sub)
    parts = (params, _car_envs(scenario), _limits(scenario))
    data_host, layout = _pack_small(parts if loop is None else (*parts, loop[1]))
    data = tuple(jnp.asarray(chunk) for chunk in data_host)

    others = []
    x0, u0 = [initial_state(scenario, params)], [initial_input(scenario, params)]
    if scenario.other is not None:  # the oncoming car: same plant, its own friction, a human driver
        others.append(_OtherDriver(scenario, params))
        x0.append(other_vehicle.initial_state(scenario, params))
        u0.append(initial_input(scenario.replace(v0_mps=scenario.other.v0_mps), params))
    cars = _Cars(x=np.stack(x0), u=np.stack(u0))
    n_x = cars.n * _NX
    if loop is None:
        out = np.asarray(_start(data, cars.x, cars.u[-1], layout))
    else:
        static = loop[0]
        out, meas = _start_loop(data, cars.x, cars.u, layout, static)
        out = np.asarray(out)
        cars.measured(np.asarray(meas))
        queue = loop_jax.initial_queue(static, cars.u[0]) if static.queue else None
        loop_state = np.asarray(_loop_state_jax(queue, jnp.asarray(cars.u[0])))
    cars.sense(out[:-_NACC])
    acc = out[-_NACC:]
    drivers = [_ControllerDriver(ctrl, scenario), *others]  # car order: the ego first
    x_first = cars.x[0]

    if loop is None:
        period = _period.bind(layout=layout, n_steps=n_sub)
    else:
        period_loop = _period_loop.bind(layout=layout, n_steps=n_sub, static=static)
    rows = _Rows()
    infos: list[dict[str, float]] = [{} for _ in drivers]
    status, message = "ok", ""
    t, k = 0.0, 0
    while True:
        U = np.empty((2, cars.n, dt.NU))  # [u_start, u_end] of each car
        for j, driver in enumerate(drivers):
            try:
                cmd, infos[j] = driver.decide(t, cars)
                U[0, j] = np.asarray(cmd.u_start, dtype=float).reshape(dt.NU)
                U[1, j] = np.asarray(cmd.u_end, dtype=float).reshape(dt.NU)
            except Exception as exc:  # noqa: BLE001 - any failure inside a step ends the run
                status = getattr(exc, "status", "error")
                status = status if status in STATUSES and status != "ok" else "error"
                message = (f"{driver.what} step failed at {_where(t, cars.x[j])}: "
                           f"{type(exc).__name__}: {exc}")  # fmt: skip
                break
            if not np.isfinite(U[:, j]).all():
                status = "error"
                message = (f"{driver.what} returned a non-finite command at "
                           f"{_where(t, cars.x[j])}: {U[1, j]}")  # fmt: skip
                break
        if status != "ok":
            break
        np.minimum(np.maximum(U, lo, out=U), hi, out=U)
        recorded = trace_every and k % trace_every == 0 or k == 0
        if recorded:
            rows.add(t, cars, U[0, 0], infos, None if loop is None else U[1, 0])

        inp = np.concatenate([cars.x.ravel(), U.ravel(), acc])
        if loop is None:
            moved, sensed = period(data, inp)
        else:
            moved, sensed, loop_state, meas = period_loop(data, inp, np.append(loop_state, k))
            loop_state, meas = np.asarray(loop_state), np.asarray(meas)
            u_stop, u_now = meas[-2 * _NU : -_NU], meas[-_NU:]
            if recorded:  # the input applied at the instant, not the command's start
                rows.u[-1] = u_now
        moved, sensed = np.asarray(moved), np.asarray(sensed)
        code, i = int(moved[n_x]), int(moved[n_x + 1])
        acc = sensed[-_NACC:]
        u_before = cars.u
        cars.x, cars.u = moved[:n_x].reshape(cars.n, _NX), U[1]
        if loop is not None:
            cars.u = cars.u.copy()
            cars.u[0] = u_stop
            cars.measured(meas)
        cars.sense(sensed[:-_NACC])
        if code == _RUNNING:
            t, k = t + dt_period, k + 1
            if t >= t_limit - 1e-9:
                message = f"time limit {t_limit:g} s reached at {_where(t, cars.x[0])}"
                break
            continue
        if code in (_DIVERGED_EGO, _DIVERGED_OTHER):
            status = "diverged"
            message = _diverged_message(code, t + plant.DT_PLANT_S * (i + 1),
                                        t + plant.DT_PLANT_S * i, cars.x[0])  # fmt: skip
            cars.u = u_before  # the last finite state is one step before the blow-up
            t = t + plant.DT_PLANT_S * i
            break
        t = t + plant.DT_PLANT_S * (i + 1)
        cars.u = U[0] + (i + 1) / n_sub * (U[1] - U[0])
        if loop is not None:
            cars.u[0] = u_stop
        if code == _HIT:
            x_o = cars.x[1]
            message = (f"collision with the other car at {_where(t, cars.x[0])}, other car at "
                       f"s = {x_o[dt.IS]:.1f} m, e = {x_o[dt.IE]:.2f} m")  # fmt: skip
        else:
            message = _end_message(cars.x[0], t, scenario.s_end_m, scenario.abort_lat_err_m)
        break

    if not rows.t or rows.t[-1] != t:  # the last instant
        rows.add(t, cars, cars.u[0], infos, None if loop is None else np.full(_NU, np.nan))
    other = cars.n == 2
    result = run_metrics.from_accumulators(
        acc, x_first, cars.x[0], dt_s=plant.DT_PLANT_S,
        lane_half_width_m=scenario.lane_half_width_m, abort_lat_err_m=scenario.abort_lat_err_m,
        other=other,
    )  # fmt: skip
    cstate = drivers[0].state
    status, message, summary = _summary(ctrl, cstate, status, message)
    info, status, message = _info_trace(ctrl, _info_columns(rows.info, raw=True), status, message)
    result["wall_time_s"] = time.perf_counter() - wall0
    result["status"] = status
    result.update(summary)
    trace = _trace_frame(
        np.asarray(rows.t), np.asarray(rows.x), np.asarray(rows.x_st), np.asarray(rows.u),
        np.asarray(rows.mu), info, scenario,
        np.asarray(rows.x_o) if other else None, _info_columns(rows.info_o) if other else None,
    )  # fmt: skip
    for name, column in _info_columns(rows.loop).items():
        trace[name] = column
    return RunOutcome(status=status, message=message, metrics=result, trace=trace,
                      final_state=cstate)  # fmt: skip


def _summary(ctrl, cstate, status: str, message: str, summary_of=None):
    """``(status, message, columns)``: the controller's summary as row columns in its namespace
    (:mod:`drifteval.control.reports`). A summary that raises ends an ``ok`` run as ``error``;
    one with a key or value that cannot be stored ends any run as ``error`` with why, without
    the controller's columns."""
    try:
        summary = (summary_of or ctrl.summary)(cstate)
    except Exception as exc:  # noqa: BLE001
        if status == "ok":
            status, message = "error", f"controller summary failed: {type(exc).__name__}: {exc}"
        return status, message, {}
    try:
        return status, message, reports.summary_columns(ctrl, summary)
    except reports.ReportError as err:
        return "error", str(err), {}


def _info_trace(ctrl, columns: dict[str, list], status: str, message: str):
    """``(columns, status, message)``: the controller's info columns in its namespace; one that
    cannot be stored ends the run as ``error`` with why, and the trace keeps the harness's
    columns only."""
    try:
        return reports.trace_columns(ctrl, columns), status, message
    except reports.ReportError as err:
        return {}, "error", str(err)


def _where(t: float, x: np.ndarray) -> str:
    return f"t = {t:.2f} s, s = {x[dt.IS]:.1f} m"


def _diverged_message(code: int, t_bad: float, t: float, x: np.ndarray) -> str:
    which = "other car's plant" if code == _DIVERGED_OTHER else "plant"
    return (f"{which} state diverged at t = {t_bad:.3f} s after {_where(t, x)} "
            f"(non-finite or beyond {V_DIVERGED_MPS:g} m/s, {R_DIVERGED_RADPS:g} rad/s)")


def _end_message(x: np.ndarray, t: float, s_end: float, abort: float) -> str:
    if abs(x[dt.IE]) > abort:
        return f"aborted: |e| = {abs(x[dt.IE]):.2f} m > {abort:g} m at {_where(t, x)}"
    return f"reached s = {s_end:g} m at t = {t:.2f} s"


def _info_columns(infos: list[dict[str, Any]], raw: bool = False) -> dict[str, Any]:
    """Columns of a list of per-row dicts (keys in order of first appearance, nan if absent),
    as float arrays, or (``raw``) as lists of the values as given."""
    keys = list(dict.fromkeys(key for d in infos for key in d))
    if raw:
        return {key: [d.get(key, np.nan) for d in infos] for key in keys}
    return {key: np.array([d.get(key, np.nan) for d in infos], dtype=float) for key in keys}


def _trace_frame(T, X, XST, U, MU, info: dict[str, np.ndarray], scenario: Scenario,
                 XO=None, info_o: dict[str, np.ndarray] | None = None) -> pd.DataFrame:  # fmt: skip
    """The trace (module docstring) from its rows as arrays: times ``(n,)``, plant states
    ``(n, 15)``, single-track states ``(n, 9)``, inputs ``(n, 6)``, frictions ``(n, 4)``, the
    controller's info columns, and with another car its states and its driver's info."""
    cols: dict[str, np.ndarray] = {
        "t_s": T,
        "s_m": X[:, dt.IS],
        "e_m": X[:, dt.IE],
        "lat_err_m": X[:, dt.IE] - scenario.e_ref_m,
        "beta_rad": XST[:, single_track.IBETA],
        "V_mps": XST[:, single_track.IV],
        "dphi_rad": XST[:, single_track.IDPHI],
    }
    cols.update({name: X[:, i] for name, i in _STATE_COLUMNS})
    cols.update({name: U[:, j] for j, name in enumerate(INPUT_COLUMNS)})
    cols.update({name: MU[:, j] for j, name in enumerate(MU_COLUMNS)})
    cols.update(info)
    if XO is not None:
        cols.update({
            "other_X_m": XO[:, dt.IX], "other_Y_m": XO[:, dt.IY],
            "other_psi_rad": XO[:, dt.IPSI], "other_s_m": XO[:, dt.IS],
            "other_e_m": XO[:, dt.IE], "other_theta_rad": XO[:, dt.ITHETA],
            "other_V_mps": np.hypot(XO[:, dt.IVX], XO[:, dt.IVY]),
            "other_beta_rad": np.arctan2(XO[:, dt.IVY], XO[:, dt.IVX]),
        })  # fmt: skip
        cols.update(info_o or {})
        p = scenario.vehicle
        cols["clearance_m"] = run_metrics.clearance(X, XO, p, p)
    return pd.DataFrame({key: np.array(v, dtype=float) for key, v in cols.items()})


# -- device controllers: the whole run as one compiled loop, a batch of runs as one call ----------


class _Lane(NamedTuple):
    """One run's loop state in :func:`_device_run` (each leaf has a leading batch axis)."""

    x: jax.Array  # (15,) plant state
    u: jax.Array  # (6,) input applied now
    t: jax.Array
    end: jax.Array  # _END_* code
    code: jax.Array  # the event code of the last period (_integrate)
    i_stop: jax.Array
    acc: jax.Array  # (N_ACC,)
    cstate: Any  # the controller's state
    info: jax.Array  # (n_info,) the last step's info
    n_rows: jax.Array  # trace rows written
    u_bad: jax.Array  # (6,) a non-finite command end
    loop: Any = None  # a real loop's state: (command queue or None, actuator state (6,))


def _rows_bucket(n: int) -> int:
    """Trace buffer rows: 4096 (every run of Table I at 10 Hz: 213 s at 15 m/s), or the next
    power of two, so one compiled shape serves nearly every run and a batch's program does not
    depend on which runs it holds."""
    return max(4096, 1 << (int(n) - 1).bit_length())


@precompiled(static_argnames=("layout", "policy", "n_steps", "max_rows", "trace_every", "loop"))
def _device_run(data, max_periods, layout, policy, n_steps: int, max_rows: int,
                trace_every: int, loop: loop_jax.LoopStatic | None = None):  # fmt: skip
    """Whole runs of a device controller ``policy`` (see :mod:`drifteval.control.esc_jax`),
    batched: ``data: (B, n)``, each row the packed ``(params, env, lim, t_limit, x0, u0,
    policy data[, loop data])``. The loop runs control periods while any run is going; a
    finished run is frozen. Returns the final lanes, the trace buffer ``(max_rows, B, n_cols)``
    and the single-track states and frictions at the final states. ``loop``: the runs' real
    loop (:mod:`drifteval.scenario.loop_jax`; the policy then sees the noisy measurement, and
    its command reaches the plant through the queue and the actuators), None for the ideal one;
    its trace rows then also hold the command and the measured channels (:data:`LOOP_COLUMNS`)."""
    tree = jax.vmap(lambda d: _unpack(d, layout))(data)
    p, env, lim, t_limit, x0, u_init, cdata = tree[:7]
    ldata = tree[7] if loop is not None else None
    n_batch = data.shape[0]
    n_info = len(policy.info_keys)
    n_cols = 1 + _NX + single_track.NX + _NU + 4 + n_info + (len(LOOP_COLUMNS) if loop else 0)
    dt_period = plant.DT_PLANT_S * n_steps
    dt_plant = plant.DT_PLANT_S

    def lane_init(p, lim, x0, cdata):
        return run_metrics.init_accumulators(x0, lim[2:], p), policy.init(cdata)

    acc, cstate = jax.vmap(lane_init)(p, lim, x0, cdata)
    zeros_i = jnp.zeros(n_batch, dtype=jnp.int32)
    lane_loop = None
    if loop is not None:
        queue = jax.vmap(partial(loop_jax.initial_queue, loop))(u_init) if loop.queue else None
        lane_loop = (queue, u_init)
    lanes = _Lane(x=x0, u=u_init, t=jnp.zeros(n_batch), end=zeros_i, code=zeros_i,
                  i_stop=jnp.zeros(n_batch), acc=acc, cstate=cstate,
                  info=jnp.zeros((n_batch, n_info)), n_rows=zeros_i,
                  u_bad=jnp.zeros((n_batch, _NU)), loop=lane_loop)  # fmt: skip
    trace = jnp.zeros((max_rows + 1, n_batch, n_cols))

    def period(k, p, env, lim, t_limit, cdata, ldata, lane: _Lane):
        x, t, u_app = lane.x, lane.t, lane.u
        x_st = dt.to_single_track(p, x)
        mu = plant.wheel_mu(p, env, x)
        if loop is None:
            u0, u1, cstate, info = policy.step(cdata, lane.cstate, x, u_app)
        else:
            x_m, x_st_m, u_m = loop_jax.measure(loop, ldata, p, x, u_app, k)
            u0, u1, cstate, info = policy.step(cdata, lane.cstate, x_m, u_m)
        finite = jnp.all(jnp.isfinite(u0)) & jnp.all(jnp.isfinite(u1))
        lo, hi = _input_limits_jax(p)
        u0c, u1c = jnp.minimum(jnp.maximum(u0, lo), hi), jnp.minimum(jnp.maximum(u1, lo), hi)
        envs = plant.Env(env.knots_s, env.knots_kappa,
                         jax.tree_util.tree_map(lambda a: a[None], env.friction))  # fmt: skip
        if loop is None:
            row = jnp.concatenate([t[None], x, x_st, u0c, mu, info])
            x_stop, code, i_stop, acc = _integrate(p, envs, lim, x[None], u0c[None], u1c[None],
                                                   lane.acc, n_steps)  # fmt: skip
            lane_loop = None
        else:
            queue, a = lane.loop
            if loop.queue:
                queue = loop_jax.push(loop, ldata, queue, k, u0c, u1c)
            lp = _LoopPeriod(loop, ldata, queue, a, k * n_steps)
            u_now = _loop_inputs(p, lp, a, u0c[None], u1c[None], 0.0, n_steps)[0][0]
            seen = jnp.stack([x_st_m[i] for i in _MEAS_INDEX])
            row = jnp.concatenate([t[None], x, x_st, u_now, mu, info, u1c, seen])
            x_stop, code, i_stop, acc, a, u_stop = _integrate(
                p, envs, lim, x[None], u0c[None], u1c[None], lane.acc, n_steps, lp)  # fmt: skip
            lane_loop = (queue, a)
        running = code == _RUNNING
        bad = (code == _DIVERGED_EGO) | (code == _DIVERGED_OTHER)
        t_event = jnp.where(bad, t + dt_plant * i_stop, t + dt_plant * (i_stop + 1.0))
        t_new = jnp.where(running, t + dt_period, t_event)
        if loop is None:
            u_event = jnp.where(bad, u_app, u0c + (i_stop + 1.0) / n_steps * (u1c - u0c))
            u_new = jnp.where(running, u1c, u_event)
        else:
            u_new = jnp.where(bad & ~running, u_app, u_stop)
        end = jnp.where(running, jnp.where(t_new >= t_limit - 1e-9, _END_TIME, _END_RUNNING),
                        _END_EVENT)  # fmt: skip
        end = jnp.where(finite, end, _END_NONFINITE)
        moved = _Lane(x=x_stop[0], u=u_new, t=t_new, end=end, code=code, i_stop=i_stop,
                      acc=acc, cstate=cstate, info=info, n_rows=lane.n_rows, u_bad=u1,
                      loop=lane_loop)  # fmt: skip
        return moved, row, finite

    def body(carry):
        k, lanes, trace = carry
        moved, row, finite = jax.vmap(partial(period, k))(p, env, lim, t_limit, cdata, ldata,
                                                          lanes)  # fmt: skip
        alive = lanes.end == _END_RUNNING
        ok = alive & finite

        def pick(mask, new, old):
            m = mask.reshape(mask.shape + (1,) * (new.ndim - 1))
            return jnp.where(m, new, old)

        keep = {name: ok for name in ("x", "u", "t", "code", "i_stop", "acc", "loop")}
        keep.update(end=alive, cstate=alive, info=alive, u_bad=alive & ~finite)
        new = {}
        for name in _Lane._fields:
            if name == "n_rows":
                continue
            mask = keep[name]
            new[name] = jax.tree_util.tree_map(partial(pick, mask), getattr(moved, name),
                                               getattr(lanes, name))  # fmt: skip
        if trace_every:
            record = (k % trace_every) == 0
            r = k // trace_every
        else:
            record, r = k == 0, jnp.asarray(0)
        # Every lane's row goes to row r of the buffer, or to its last (scratch) row between
        # recorded instants; a lane's rows past its n_rows are never read, so a finished lane
        # may overwrite them. Written without reading the buffer, the update stays in place.
        trace = jax.lax.dynamic_update_index_in_dim(trace, row, jnp.where(record, r, max_rows), 0)
        new["n_rows"] = jnp.where(ok & record, r + 1, lanes.n_rows)
        return k + 1, _Lane(**new), trace

    def cond(carry):
        k, lanes, _ = carry
        return (k < max_periods) & jnp.any(lanes.end == _END_RUNNING)

    _, lanes, trace = jax.lax.while_loop(cond, body, (jnp.asarray(0), lanes, trace))
    x_st = jax.vmap(dt.to_single_track)(p, lanes.x)
    mu = jax.vmap(plant.wheel_mu)(p, env, lanes.x)
    return lanes, trace, x_st, mu


def _run_device(scenarios: list[Scenario], devices: list, trace_every: int, wall0: float,
                ctrls: list) -> list[RunOutcome]:  # fmt: skip
    """Runs of device controllers ``devices[i] = (policy, data)`` (one policy) of the
    controllers ``ctrls`` as one call."""
    policy = devices[0][0]
    packed, layouts = [], set()
    n_sub = int(round(scenarios[0].control_period_s / plant.DT_PLANT_S))
    max_periods = 0
    done: dict[int, np.ndarray] = {}  # a padding lane is a run of the batch again
    statics = set()
    for sc, (_, cdata) in zip(scenarios, devices):
        if id(sc) not in done:
            params = sc.vehicle
            env = plant.make_env(sc.road, sc.friction, e_ref_m=sc.e_ref_m)
            tree = (params, env, _limits(sc), np.asarray(sc.time_limit_s, dtype=float),
                    initial_state(sc, params), initial_input(sc, params), cdata)  # fmt: skip
            loop = loop_jax.loop_parts(sc.loop, params.ideal_actuators, n_sub)
            statics.add(None if loop is None else loop[0])
            done[id(sc)], layout = _pack(tree if loop is None else (*tree, loop[1]))
            layouts.add(layout)
        packed.append(done[id(sc)])
        max_periods = max(max_periods, int(sc.time_limit_s / sc.control_period_s) + 2)
    if len(layouts) != 1 or len(statics) != 1:
        raise ValueError("runs of one device batch must share their shapes (road knots, loop)")
    layout, static = layouts.pop(), statics.pop()
    need = max_periods // trace_every + 2 if trace_every else 1
    out = _device_run(jnp.asarray(np.stack(packed)), max_periods, layout=layout, policy=policy,
                      n_steps=n_sub, max_rows=_rows_bucket(need), trace_every=int(trace_every),
                      loop=static)  # fmt: skip
    lanes, trace, x_st_end, mu_end = jax.device_get(out)
    wall = (time.perf_counter() - wall0) / len(scenarios)
    outcomes = []
    for b, sc in enumerate(scenarios):
        lane = jax.tree_util.tree_map(lambda a: a[b], lanes)
        x, t = np.asarray(lane.x), float(lane.t)
        status, message = "ok", ""
        if int(lane.end) == _END_NONFINITE:
            status = "error"
            message = (f"controller returned a non-finite command at {_where(t, x)}: "
                       f"{np.asarray(lane.u_bad)}")  # fmt: skip
        elif int(lane.end) == _END_EVENT and int(lane.code) in (_DIVERGED_EGO, _DIVERGED_OTHER):
            status = "diverged"  # t, x: the last finite state, one plant step before
            message = _diverged_message(int(lane.code), t + plant.DT_PLANT_S, t, x)
        elif int(lane.end) == _END_EVENT:
            message = _end_message(x, t, sc.s_end_m, sc.abort_lat_err_m)
        else:
            message = f"time limit {sc.time_limit_s:g} s reached at {_where(t, x)}"
        rows = trace[: int(lane.n_rows), b, :]
        if rows.shape[0] == 0 or rows[-1, 0] != t:  # the last instant
            last = np.concatenate([[t], x, x_st_end[b], lane.u, mu_end[b], lane.info])
            last = np.concatenate([last, np.full(rows.shape[1] - last.size, np.nan)])
            rows = np.concatenate([rows, last[None]], axis=0)
        i0 = 1 + _NX + single_track.NX
        i_info = i0 + _NU + 4
        info = {key: rows[:, i_info + j] for j, key in enumerate(policy.info_keys)}
        info, status, message = _info_trace(ctrls[b], info, status, message)
        frame = _trace_frame(rows[:, 0], rows[:, 1 : 1 + _NX], rows[:, 1 + _NX : i0],
                             rows[:, i0 : i0 + _NU], rows[:, i0 + _NU : i_info], info, sc)
        if static is not None:
            i_loop = i_info + len(policy.info_keys)
            for j, name in enumerate(LOOP_COLUMNS):
                frame[name] = rows[:, i_loop + j]
        result = run_metrics.from_accumulators(
            lane.acc, initial_state(sc, sc.vehicle), x, dt_s=plant.DT_PLANT_S,
            lane_half_width_m=sc.lane_half_width_m, abort_lat_err_m=sc.abort_lat_err_m,
            other=False,
        )  # fmt: skip
        status, message, summary = _summary(ctrls[b], lane.cstate, status, message,
                                            summary_of=policy.summary)  # fmt: skip
        result["wall_time_s"] = wall
        result["status"] = status
        result.update(summary)
        outcomes.append(RunOutcome(status=status, message=message, metrics=result, trace=frame,
                                   final_state=lane.cstate))  # fmt: skip
    return outcomes


# -- trace files ----------------------------------------------------------------------------------


def write_trace(
    path: str | Path,
    trace: pd.DataFrame,
    scenario: Scenario,
    *,
    metrics: dict[str, Any] | None = None,
    controller: str | None = None,
) -> Path:
    """Write ``trace`` as Parquet with the scenario (ice patches included) as JSON in the schema
    metadata, plus the run's metrics and controller name; atomic (temporary file + rename)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # From the columns' arrays, not pa.Table.from_pandas (half the time; the index was never
    # kept, and every column is float64, so read_trace gets the same frame back).
    table = pa.table({name: trace[name].to_numpy() for name in trace.columns})
    extra = {"controller": controller, "metrics": json_safe(metrics or {})}
    meta = {
        TRACE_META_KEY: json.dumps(scenario.to_dict()).encode(),
        TRACE_EXTRA_KEY: json.dumps(extra).encode(),
    }
    table = table.replace_schema_metadata(meta)
    # No dictionary pages: a float column rarely repeats enough for one, and trying costs as
    # much as the rest of the write (an 800 m trace: 1.7 -> 0.9 ms, and 10% smaller).
    atomic_write(path, lambda f: pq.write_table(table, f, use_dictionary=False))
    return path


def read_trace(path: str | Path) -> tuple[pd.DataFrame, Scenario]:
    """Inverse of :func:`write_trace`: the trace and its scenario. The run's metrics and
    controller name (if stored) are in ``trace.attrs["metrics"]`` / ``["controller"]``."""
    import pyarrow.parquet as pq

    table = pq.read_table(path)
    meta = table.schema.metadata or {}
    if TRACE_META_KEY not in meta:
        raise ValueError(f"{path} is not a drifteval trace (no scenario in its metadata)")
    scenario = Scenario.from_dict(json.loads(meta[TRACE_META_KEY]))
    frame = table.to_pandas()
    extra = json.loads(meta.get(TRACE_EXTRA_KEY, b"{}"))
    frame.attrs["metrics"] = extra.get("metrics", {})
    frame.attrs["controller"] = extra.get("controller")
    return frame, scenario
