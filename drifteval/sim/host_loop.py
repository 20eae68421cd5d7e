"""The host loop: a controller that is a host-side Python object (the MPC, a user's plugin)
decides on the host every control period, and one jitted call per period
(:func:`drifteval.sim.period._period`, or :func:`~drifteval.sim.period._period_loop` with a real
loop) integrates every car. Only the states the drivers need cross to the host, packed in one
vector; the trace is kept as arrays of states and built at the end."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from drifteval._jax import jnp
from drifteval._pytree import pack_small as _pack_small
from drifteval.control.base import Controller, Measurement, OtherMeasurement
from drifteval.scenario import loop_jax
from drifteval.scenario.scenarios import Scenario
from drifteval.sim import metrics as run_metrics
from drifteval.sim import other_vehicle, plant
from drifteval.sim.outcome import (LOOP_COLUMNS, _MEAS_INDEX, RunOutcome, _diverged_message,
                                   _end_message, _info_columns, _info_trace, _summary,
                                   _trace_frame, _where, never_ran)
from drifteval.sim.period import (_DIVERGED_EGO, _DIVERGED_OTHER, _HIT, _NACC, _NU, _NX,
                                  _RUNNING, _loop_state_jax, _period, _period_loop, _start,
                                  _start_loop)
from drifteval.sim.start import _car_envs, _limits, initial_input, initial_state, input_limits
from drifteval.sim.status import CLOSED_LOOP, RunStatus
from drifteval.vehicle import double_track as dt
from drifteval.vehicle.params import VehicleParams


class _Rows:
    """The trace's control instants, kept as arrays of states (rows built at the end)."""

    def __init__(self) -> None:
        self.t, self.x, self.x_st, self.u, self.mu = [], [], [], [], []
        self.info, self.x_o, self.info_o, self.loop = [], [], [], []

    def add(self, t: float, cars: "_Cars", u, infos: list[dict[str, float]],
            command=None) -> None:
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
                                for key in other_vehicle.INFO_KEYS})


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
        self.ctrl, self.state = ctrl, ctrl.init(scenario.controller_view())

    def decide(self, t: float, cars: "_Cars"):
        other = None if cars.n == 1 else OtherMeasurement(x_plant=cars.x[1], xdot=cars.xdot_other)
        if cars.meas_x is None:  # perfect sensing
            meas = Measurement(t=t, x_st=cars.x_st, x_plant=cars.x[0], u_applied=cars.u[0],
                               other=other)
        else:
            meas = Measurement(t=t, x_st=cars.meas_x_st, x_plant=cars.meas_x,
                               u_applied=cars.meas_u, other=other)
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
    (:func:`_period`) integrates all cars as one stage. ``wall_time_s``: the wall time since
    ``wall0``, the trace's making included."""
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
    status, message = RunStatus.OK, ""
    t, k = 0.0, 0
    while True:
        U, status, message = _decide(drivers, t, cars, infos)
        if status != RunStatus.OK:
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
            status = RunStatus.DIVERGED
            message = _diverged_message(code, t + plant.DT_PLANT_S * (i + 1),
                                        t + plant.DT_PLANT_S * i, cars.x[0])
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
                       f"s = {x_o[dt.IS]:.1f} m, e = {x_o[dt.IE]:.2f} m")
        else:
            message = _end_message(cars.x[0], t, scenario.s_end_m, scenario.abort_lat_err_m)
        break

    status, message = never_ran(status, message, t, dt_period)
    return _outcome(scenario, ctrl, drivers[0].state, status, message, t, cars, rows, infos,
                    acc, x_first, loop is not None, wall0)


def _decide(drivers, t: float, cars: "_Cars", infos: list[dict[str, float]]):
    """Every car's command for the period from ``t``: ``(U, status, message)``, ``U: (2, cars,
    NU)`` the ``[u_start, u_end]`` of each car (``infos[j]`` set to driver j's info); a step
    that raises or returns a non-finite command ends the run with its status (an exception may
    name it: an MPC's ``solver_failed``; any other failure is an ``error``)."""
    U = np.empty((2, cars.n, dt.NU))
    for j, driver in enumerate(drivers):
        try:
            cmd, infos[j] = driver.decide(t, cars)
            U[0, j] = np.asarray(cmd.u_start, dtype=float).reshape(dt.NU)
            U[1, j] = np.asarray(cmd.u_end, dtype=float).reshape(dt.NU)
        except Exception as exc:  # noqa: BLE001 - any failure inside a step ends the run
            named = getattr(exc, "status", None)
            status = RunStatus(named) if named in CLOSED_LOOP[1:] else RunStatus.ERROR
            return U, status, (f"{driver.what} step failed at {_where(t, cars.x[j])}: "
                               f"{type(exc).__name__}: {exc}")
        if not np.isfinite(U[:, j]).all():
            return U, RunStatus.ERROR, (f"{driver.what} returned a non-finite command at "
                                        f"{_where(t, cars.x[j])}: {U[1, j]}")
    return U, RunStatus.OK, ""


def _outcome(scenario: Scenario, ctrl, cstate, status, message: str, t: float, cars: "_Cars",
             rows: "_Rows", infos, acc, x_first, looped: bool, wall0: float) -> RunOutcome:
    """The ended run's outcome: its last instant in the trace, the metrics from the
    accumulators, the controller's summary and info columns, the trace frame."""
    if not rows.t or rows.t[-1] != t:  # the last instant
        rows.add(t, cars, cars.u[0], infos, np.full(_NU, np.nan) if looped else None)
    other = cars.n == 2
    result = run_metrics.from_accumulators(
        acc, x_first, cars.x[0], dt_s=plant.DT_PLANT_S,
        lane_half_width_m=scenario.lane_half_width_m, abort_lat_err_m=scenario.abort_lat_err_m,
        other=other,
    )
    status, message, summary = _summary(ctrl, cstate, status, message)
    info, status, message = _info_trace(ctrl, _info_columns(rows.info, raw=True), status, message)
    result["wall_time_s"] = math.nan  # set below, once the trace is built
    result["status"] = status.value
    result.update(summary)
    trace = _trace_frame(
        np.asarray(rows.t), np.asarray(rows.x), np.asarray(rows.x_st), np.asarray(rows.u),
        np.asarray(rows.mu), info, scenario,
        np.asarray(rows.x_o) if other else None, _info_columns(rows.info_o) if other else None,
    )
    for name, column in _info_columns(rows.loop).items():
        trace[name] = column
    result["wall_time_s"] = time.perf_counter() - wall0
    return RunOutcome(status=status, message=message, metrics=result, trace=trace,
                      final_state=cstate)
