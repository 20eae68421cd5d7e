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

It never raises for a failure during the run (style.md, status not exceptions):

- ``diverged``: the plant state became non-finite or left any physical range;
- ``error``: the controller raised, or returned a non-finite command;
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
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

import jax
import numpy as np
import pandas as pd

from drifteval.control.base import Controller, Measurement, OtherMeasurement
from drifteval.scenario.scenarios import Scenario
from drifteval.sim import metrics as run_metrics
from drifteval.sim import other_vehicle, plant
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


@dataclass
class RunOutcome:
    status: str  # one of STATUSES
    message: str  # why the run ended (always set)
    metrics: dict[str, Any]  # metrics.METRIC_COLUMNS plus the controller's summary keys
    trace: pd.DataFrame  # down-sampled time history, columns in the module docstring


@partial(jax.jit, static_argnames=("n_steps",))
def _period(p: VehicleParams, env: plant.Env, x, u_start, u_end, n_steps: int):
    """One control period: plant states after each step ``(n_steps, 15)``, the single-track
    measurement ``(9,)`` and wheel frictions ``(4,)`` at its end. One dispatch per period."""
    X = plant.advance_trajectory(p, env, x, u_start, u_end, n_steps)
    return X, dt.to_single_track(p, X[-1]), plant.wheel_mu(p, env, X[-1])


@jax.jit
def _measure(p: VehicleParams, env: plant.Env, x):
    return dt.to_single_track(p, x), plant.wheel_mu(p, env, x)


@jax.jit
def _derivative(p: VehicleParams, env: plant.Env, x, u):
    """Plant state derivative ``(15,)`` at ``x`` under input ``u`` (the sensed accelerations)."""
    return dt.derivative(p, x, u, plant.kappa_at(env, x[dt.IS]), plant.wheel_mu(p, env, x))


def initial_state(scenario: Scenario, params: VehicleParams | None = None) -> np.ndarray:
    """Plant state ``(15,)``: centred at ``e_ref_m`` at ``s0_m``, heading along the road at the
    initial speed, wheels rolling without slip, no load transfer. ``params``: None = the
    scenario's car."""
    params = scenario.vehicle if params is None else params
    road = scenario.road
    v0 = scenario.initial_speed_mps
    x_st = single_track.steady_state(params, v0, e=scenario.e_ref_m, s=scenario.s0_m)
    X0, Y0 = road.frenet_to_xy(scenario.s0_m, scenario.e_ref_m)
    psi0 = float(road.heading(scenario.s0_m))
    return np.asarray(dt.from_single_track(params, x_st, float(X0), float(Y0), psi0), dtype=float)


def initial_input(scenario: Scenario, params: VehicleParams | None = None) -> np.ndarray:
    """Plant input ``(6,)`` applied before the first command: straight wheels, engine torque
    balancing the drag at the initial speed (cruising)."""
    params = scenario.vehicle if params is None else params
    v0 = scenario.initial_speed_mps
    drag = params.drag_quad * v0**2 + params.drag_roll * np.tanh(v0)
    u = np.zeros(dt.NU)
    u[1] = min(drag * params.R_r, params.tau_eng_max)
    return u


def input_limits(params: VehicleParams) -> tuple[np.ndarray, np.ndarray]:
    """Per-component plant input bounds ``(lo, hi)``, each ``(6,)`` (brakes per wheel = half
    the axle limit)."""
    bf, br = 0.5 * params.tau_brake_f_max, 0.5 * params.tau_brake_r_max
    lo = np.array([-params.delta_max, 0.0, -bf, -bf, -br, -br])
    hi = np.array([params.delta_max, params.tau_eng_max, 0.0, 0.0, 0.0, 0.0])
    return lo, hi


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
    if not isinstance(scenario, Scenario):
        raise TypeError(f"scenario must be a Scenario, got {type(scenario).__name__}")
    if params is not None and params != scenario.vehicle:
        scenario = scenario.replace(vehicle=params)
    params = scenario.vehicle
    if int(trace_every) != trace_every or trace_every < 0:
        raise ValueError(f"trace_every must be an integer >= 0, got {trace_every!r}")
    if isinstance(controller, str):
        from drifteval.control.registry import make_controller

        ctrl = make_controller(controller, scenario, **controller_options)  # reads the car
    else:
        if controller_options:
            raise TypeError("controller options are only accepted with a controller name")
        ctrl = controller

    env = plant.make_env(scenario.road, scenario.friction)
    n_sub = int(round(scenario.control_period_s / plant.DT_PLANT_S))
    lo, hi = input_limits(params)
    s_end, abort = scenario.s_end_m, scenario.abort_lat_err_m
    t_limit = scenario.time_limit_s

    x = initial_state(scenario, params)
    u_applied = initial_input(scenario, params)
    x_st, mu = (np.asarray(a) for a in _measure(params, env, x))
    cstate = ctrl.init(scenario)

    other = scenario.other is not None
    history_o: list[np.ndarray] = []
    if other:  # the oncoming car: same plant, its own friction, a human driver
        env_o = plant.make_env(scenario.road, scenario.other.friction(scenario.friction.base_mu))
        driver = other_vehicle.HumanDriver(scenario, params)
        dstate = driver.init()
        x_o = other_vehicle.initial_state(scenario, params)
        u_applied_o = initial_input(scenario.replace(v0_mps=scenario.other.v0_mps), params)
        mu_o = np.asarray(_measure(params, env_o, x_o)[1])
        history_o.append(x_o[None, :])
    info_o: dict[str, float] = {}

    history = [x[None, :]]  # plant-rate states, for the metrics
    rows: list[dict[str, float]] = []
    info: dict[str, float] = {}
    status, message = "ok", ""
    t, k = 0.0, 0
    while True:
        sensed = None
        if other:
            xdot_o = np.asarray(_derivative(params, env_o, x_o, u_applied_o))
            sensed = OtherMeasurement(x_plant=x_o, xdot=xdot_o)
        meas = Measurement(t=t, x_st=x_st, x_plant=x, u_applied=u_applied, other=sensed)
        try:
            cmd, cstate, info = ctrl.step(cstate, meas)
            u0 = np.asarray(cmd.u_start, dtype=float).reshape(dt.NU)
            u1 = np.asarray(cmd.u_end, dtype=float).reshape(dt.NU)
        except Exception as exc:  # noqa: BLE001 - any failure inside a step ends the run
            status = getattr(exc, "status", "error")
            status = status if status in STATUSES and status != "ok" else "error"
            message = f"controller step failed at {_where(t, x)}: {type(exc).__name__}: {exc}"
            break
        if not (np.all(np.isfinite(u0)) and np.all(np.isfinite(u1))):
            status = "error"
            message = f"controller returned a non-finite command at {_where(t, x)}: {u1}"
            break
        u0, u1 = np.clip(u0, lo, hi), np.clip(u1, lo, hi)
        if other:
            cmd_o, dstate, info_o = driver.step(dstate, t, x_o, mu_o, u_applied_o)
            uo0, uo1 = np.clip(cmd_o.u_start, lo, hi), np.clip(cmd_o.u_end, lo, hi)
        if trace_every and k % trace_every == 0 or k == 0:
            rows.append(_row(t, x, x_st, u0, mu, info, scenario,
                             *((x_o, info_o, params) if other else ())))  # fmt: skip

        X, x_st_next, mu_next = _period(params, env, x, u0, u1, n_sub)
        X = np.asarray(X)
        t_steps = t + plant.DT_PLANT_S * np.arange(1, n_sub + 1)
        bad = _diverged(X)
        if other:
            X_o, _, mu_o_next = _period(params, env_o, x_o, uo0, uo1, n_sub)
            X_o = np.asarray(X_o)
            bad_o = _diverged(X_o)
            bad |= bad_o
        if bad.any():
            i = int(np.argmax(bad))
            history.append(X[:i])
            which = "other car's plant" if other and bad_o[i] else "plant"
            status = "diverged"
            message = (f"{which} state diverged at t = {t_steps[i]:.3f} s after {_where(t, x)} "
                       f"(non-finite or beyond {V_DIVERGED_MPS:g} m/s, {R_DIVERGED_RADPS:g} rad/s)")
            if other:
                history_o.append(X_o[:i])
                x_o = X_o[i - 1] if i > 0 else x_o
            x = X[i - 1] if i > 0 else x
            t = t_steps[i - 1] if i > 0 else t
            break
        done = (X[:, dt.IS] >= s_end) | (np.abs(X[:, dt.IE]) > abort)
        hit = np.zeros(n_sub, dtype=bool)
        if other:
            hit = run_metrics.rectangles_overlap(run_metrics.body_rectangle(X, params),
                                                 run_metrics.body_rectangle(X_o, params))
        if done.any() or hit.any():
            i = int(np.argmax(done | hit))
            history.append(X[: i + 1])
            x, t = X[i], float(t_steps[i])
            u_applied = u0 + (i + 1) / n_sub * (u1 - u0)
            if other:
                history_o.append(X_o[: i + 1])
                x_o = X_o[i]
                u_applied_o = uo0 + (i + 1) / n_sub * (uo1 - uo0)
            if hit[i]:
                message = (f"collision with the other car at {_where(t, x)}, other car at "
                           f"s = {x_o[dt.IS]:.1f} m, e = {x_o[dt.IE]:.2f} m")
            elif abs(x[dt.IE]) > abort:
                message = f"aborted: |e| = {abs(x[dt.IE]):.2f} m > {abort:g} m at {_where(t, x)}"
            else:
                message = f"reached s = {s_end:g} m at t = {t:.2f} s"
            break
        history.append(X)
        x, t, u_applied = X[-1], float(t_steps[-1]), u1
        x_st, mu = np.asarray(x_st_next), np.asarray(mu_next)
        if other:
            history_o.append(X_o)
            x_o, u_applied_o, mu_o = X_o[-1], uo1, np.asarray(mu_o_next)
        k += 1
        if t >= t_limit - 1e-9:
            message = f"time limit {t_limit:g} s reached at {_where(t, x)}"
            break

    if not rows or rows[-1]["t_s"] != t:  # the last instant
        x_st, mu = (np.asarray(a) for a in _measure(params, env, x))
        rows.append(_row(t, x, x_st, u_applied, mu, info, scenario,
                         *((x_o, info_o, params) if other else ())))  # fmt: skip
    states = np.concatenate(history, axis=0)
    states_o = np.concatenate(history_o, axis=0) if other else None
    times = plant.DT_PLANT_S * np.arange(states.shape[0])
    result = run_metrics.state_metrics(
        times, states,
        e_ref_m=scenario.e_ref_m,
        lane_half_width_m=scenario.lane_half_width_m,
        abort_lat_err_m=abort,
        left_edge_m=scenario.road.left_edge_m,
        right_edge_m=scenario.road.right_edge_m,
        params=params,
        X_other=states_o,
    )  # fmt: skip
    try:
        summary = {key: v if isinstance(v, str) else float(v)
                   for key, v in ctrl.summary(cstate).items()}
    except Exception as exc:  # noqa: BLE001
        summary = {}
        if status == "ok":
            status, message = "error", f"controller summary failed: {type(exc).__name__}: {exc}"
    result["wall_time_s"] = time.perf_counter() - wall0
    result["status"] = status
    result.update(summary)
    trace = pd.DataFrame(rows)
    return RunOutcome(status=status, message=message, metrics=result, trace=trace)


def _where(t: float, x: np.ndarray) -> str:
    return f"t = {t:.2f} s, s = {x[dt.IS]:.1f} m"


def _diverged(X: np.ndarray) -> np.ndarray:
    """Which plant-rate states ``X: (n, 15)`` are a numerical blow-up, ``(n,)``."""
    bad = ~np.all(np.isfinite(X), axis=1)
    bad |= np.hypot(X[:, dt.IVX], X[:, dt.IVY]) > V_DIVERGED_MPS
    bad |= np.abs(X[:, dt.IR]) > R_DIVERGED_RADPS
    return bad


def _row(t, x, x_st, u, mu, info, scenario: Scenario, x_o=None, info_o=None,
         params: VehicleParams | None = None) -> dict[str, float]:  # fmt: skip
    row = {
        "t_s": float(t),
        "s_m": float(x[dt.IS]),
        "e_m": float(x[dt.IE]),
        "lat_err_m": float(x[dt.IE] - scenario.e_ref_m),
        "beta_rad": float(x_st[single_track.IBETA]),
        "V_mps": float(x_st[single_track.IV]),
        "dphi_rad": float(x_st[single_track.IDPHI]),
    }
    row.update({name: float(x[i]) for name, i in _STATE_COLUMNS})
    row.update(zip(INPUT_COLUMNS, map(float, u)))
    row.update(zip(MU_COLUMNS, map(float, mu)))
    row.update({key: float(value) for key, value in info.items()})
    if x_o is not None:
        row.update({
            "other_X_m": float(x_o[dt.IX]), "other_Y_m": float(x_o[dt.IY]),
            "other_psi_rad": float(x_o[dt.IPSI]), "other_s_m": float(x_o[dt.IS]),
            "other_e_m": float(x_o[dt.IE]), "other_theta_rad": float(x_o[dt.ITHETA]),
            "other_V_mps": float(np.hypot(x_o[dt.IVX], x_o[dt.IVY])),
            "other_beta_rad": float(np.arctan2(x_o[dt.IVY], x_o[dt.IVX])),
        })  # fmt: skip
        row.update({key: float(info_o.get(key, np.nan)) for key in other_vehicle.INFO_KEYS})
        row["clearance_m"] = float(run_metrics.clearance(x[None], x_o[None], params, params)[0])
    return row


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
    table = pa.Table.from_pandas(trace, preserve_index=False)
    extra = {"controller": controller, "metrics": _jsonable(metrics or {})}
    meta = dict(table.schema.metadata or {})
    meta[TRACE_META_KEY] = json.dumps(scenario.to_dict()).encode()
    meta[TRACE_EXTRA_KEY] = json.dumps(extra).encode()
    table = table.replace_schema_metadata(meta)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    pq.write_table(table, tmp)
    with open(tmp, "rb") as fh:  # flush to disk before the rename makes the file count
        os.fsync(fh.fileno())
    os.replace(tmp, path)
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


def _jsonable(d: dict[str, Any]) -> dict[str, Any]:
    """Floats as floats (NaN -> None), bools as bools, numpy scalars unwrapped."""
    out = {}
    for key, value in d.items():
        if isinstance(value, (bool, np.bool_)):
            out[key] = bool(value)
        elif isinstance(value, (int, float, np.integer, np.floating)):
            value = float(value) if not isinstance(value, (int, np.integer)) else int(value)
            out[key] = None if isinstance(value, float) and not np.isfinite(value) else value
        else:
            out[key] = value
    return out
