"""The host loop: a controller that is a host-side Python object (the MPC, a user's plugin)
decides on the host every control period, and one jitted call per period
(:func:`drifteval.sim.period.advance_period`, or
:func:`~drifteval.sim.period.advance_period_loop` with a real loop) integrates every car. Only the states the drivers need cross to the host, packed in small
vectors that it reads by name (:class:`~drifteval.sim.period.PeriodEnd`); the trace is kept as
arrays of states and built at the end."""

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
from drifteval.sim.outcome import (LOOP_COLUMNS, MEAS_INDEX, RunOutcome, controller_summary,
                                   diverged_message, end_message, info_columns, info_trace,
                                   never_ran, trace_frame, where_text)
from drifteval.sim.period import (DIVERGED_EGO, DIVERGED_OTHER, HIT, NU, RUNNING, HostView,
                                  Measured, PeriodEnd, advance_period, advance_period_loop,
                                  loop_state, period_input, start_period, start_period_loop)
from drifteval.sim.start import car_envs, initial_input, initial_state, input_limits, run_limits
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
    values = [*np.asarray(command, dtype=float), *(x_st[i] for i in MEAS_INDEX)]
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
    """The host's view of every car, the ego first (car axis 0, as :func:`advance_period`'s): plant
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

    def sense(self, view: HostView) -> None:
        """Take what the host reads at the cars' states."""
        self.x_st, self.mu, self.xdot_other = view.x_st, view.mu, view.xdot_other

    def measure(self, measured: Measured) -> None:
        """Take a real loop's measurement of the ego."""
        self.meas_x, self.meas_x_st, self.meas_u = measured

    def advance(self, end: PeriodEnd, u: np.ndarray) -> None:
        """Take a period's end: the states, what is sensed and measured there, and ``u: (C, 6)``
        the inputs applied at its last step (:func:`_with_actuators`)."""
        self.x, self.u = end.x, u
        if end.measured is not None:
            self.measure(end.measured)
        self.sense(end.view)


def _initial_cars(scenario: Scenario) -> tuple[_Cars, list]:
    """The cars at the start, the ego first, and the drivers of the cars but the ego's (in S3
    the oncoming car: same plant, its own friction, a human driver)."""
    params = scenario.vehicle
    others = []
    x0, u0 = [initial_state(scenario, params)], [initial_input(scenario, params)]
    if scenario.other is not None:
        others.append(_OtherDriver(scenario, params))
        x0.append(other_vehicle.initial_state(scenario, params))
        u0.append(initial_input(scenario.replace(v0_mps=scenario.other.v0_mps), params))
    return _Cars(x=np.stack(x0), u=np.stack(u0)), others


def _with_actuators(u: np.ndarray, end: PeriodEnd) -> np.ndarray:
    """The inputs ``u: (C, 6)`` applied at a period's last step: in a real loop the ego's is its
    actuators' (``end.u_stop``), not its command's."""
    if end.u_stop is None:
        return u
    u = u.copy()
    u[0] = end.u_stop
    return u


class _Program:
    """One run's jitted period program bound to its numbers (packed once):
    :func:`advance_period`, or :func:`advance_period_loop` with a real loop, whose state between periods it keeps
    (``loop_state``); ``n_sub`` plant steps a period of ``dt_period`` s."""

    def __init__(self, scenario: Scenario) -> None:
        params = scenario.vehicle
        self.n_sub = int(round(scenario.control_period_s / plant.DT_PLANT_S))
        self.dt_period = plant.DT_PLANT_S * self.n_sub  # as t + DT * arange(1, n + 1)[-1]
        loop = loop_jax.loop_parts(scenario.loop, params.ideal_actuators, self.n_sub)
        parts = (params, car_envs(scenario), run_limits(scenario))
        data_host, self.layout = _pack_small(parts if loop is None else (*parts, loop[1]))
        self.data = tuple(jnp.asarray(chunk) for chunk in data_host)
        self.static = None if loop is None else loop[0]
        self.loop_state = None
        if loop is None:
            self._call = advance_period.bind(layout=self.layout, n_steps=self.n_sub)
        else:
            self._call = advance_period_loop.bind(layout=self.layout, n_steps=self.n_sub,
                                           static=self.static)

    @property
    def looped(self) -> bool:
        return self.static is not None

    def start(self, cars: _Cars) -> np.ndarray:
        """Sense ``cars`` at their initial states (in a real loop measure the ego and fill the
        command queue with its initial input); returns the running metrics there."""
        if self.static is None:
            out = start_period(self.data, cars.x, cars.u[-1], self.layout)
        else:
            out, meas = start_period_loop(self.data, cars.x, cars.u, self.layout, self.static)
            cars.measure(Measured.unpack(np.asarray(meas)))
            queue = loop_jax.initial_queue(self.static, cars.u[0]) if self.static.queue else None
            self.loop_state = np.asarray(loop_state(queue, jnp.asarray(cars.u[0])))
        view = HostView.unpack(np.asarray(out), cars.n)
        cars.sense(view)
        return view.acc

    def period(self, cars: _Cars, U: np.ndarray, acc: np.ndarray, k: int) -> PeriodEnd:
        """Control period ``k`` of every car from ``cars`` under the clipped commands ``U: (2, C,
        6)`` (each car's ``[u_start, u_end]``), ``acc`` the running metrics at its start."""
        inp = period_input(cars.x, U, acc)
        if self.static is None:
            return PeriodEnd.unpack(cars.n, *self._call(self.data, inp))
        out = self._call(self.data, inp, np.append(self.loop_state, k))
        end = PeriodEnd.unpack(cars.n, *out)
        self.loop_state = end.loop_state
        return end


def run_host(scenario: Scenario, ctrl, trace_every: int, wall0: float) -> RunOutcome:
    """The per-period path: each period every car's driver decides on the host (the run's
    controller for the ego; in S3 the other car's human driver), then one jitted call
    (:func:`advance_period`) integrates all cars as one stage. ``wall_time_s``: the wall time since
    ``wall0``, the trace's making included."""
    lo, hi = input_limits(scenario.vehicle)
    program = _Program(scenario)
    cars, others = _initial_cars(scenario)
    acc = program.start(cars)
    drivers = [_ControllerDriver(ctrl, scenario), *others]  # car order: the ego first
    x_first = cars.x[0]
    rows = _Rows()
    infos: list[dict[str, float]] = [{} for _ in drivers]
    t, k = 0.0, 0
    while True:
        U, status, message = _decide(drivers, t, cars, infos)
        if status != RunStatus.OK:
            break
        np.minimum(np.maximum(U, lo, out=U), hi, out=U)
        recorded = trace_every and k % trace_every == 0 or k == 0
        if recorded:
            rows.add(t, cars, U[0, 0], infos, U[1, 0] if program.looped else None)
        end = program.period(cars, U, acc, k)
        if recorded and end.u_now is not None:
            rows.u[-1] = end.u_now  # the input applied at the instant, not the command's start
        acc, u_before = end.view.acc, cars.u
        cars.advance(end, _with_actuators(U[1], end))
        if end.code != RUNNING:
            t, status, message = _event_end(scenario, program.n_sub, end, t, U, u_before, cars)
            break
        t, k = t + program.dt_period, k + 1
        if t >= scenario.time_limit_s - 1e-9:
            where = where_text(t, cars.x[0])
            message = f"time limit {scenario.time_limit_s:g} s reached at {where}"
            break

    status, message = never_ran(status, message, t, program.dt_period)
    return _outcome(scenario, ctrl, drivers[0].state, status, message, t, cars, rows, infos,
                    acc, x_first, program.looped, wall0)


def _event_end(scenario: Scenario, n_sub: int, end: PeriodEnd, t: float, U: np.ndarray,
               u_before: np.ndarray, cars: _Cars) -> tuple[float, RunStatus, str]:
    """The run's end at the event of the period from ``t`` (``U`` its commands, ``u_before``
    the inputs applied at its start): ``(t, status, message)`` at the event, ``cars.u`` set
    to the inputs applied then."""
    i = end.i_stop
    if end.code in (DIVERGED_EGO, DIVERGED_OTHER):
        message = diverged_message(end.code, t + plant.DT_PLANT_S * (i + 1),
                                    t + plant.DT_PLANT_S * i, cars.x[0])
        cars.u = u_before  # the last finite state is one step before the blow-up
        return t + plant.DT_PLANT_S * i, RunStatus.DIVERGED, message
    t = t + plant.DT_PLANT_S * (i + 1)
    cars.u = _with_actuators(U[0] + (i + 1) / n_sub * (U[1] - U[0]), end)
    if end.code == HIT:
        x_o = cars.x[1]
        message = (f"collision with the other car at {where_text(t, cars.x[0])}, other car at "
                   f"s = {x_o[dt.IS]:.1f} m, e = {x_o[dt.IE]:.2f} m")
    else:
        message = end_message(cars.x[0], t, scenario.s_end_m, scenario.abort_lat_err_m)
    return t, RunStatus.OK, message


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
            return U, status, (f"{driver.what} step failed at {where_text(t, cars.x[j])}: "
                               f"{type(exc).__name__}: {exc}")
        if not np.isfinite(U[:, j]).all():
            return U, RunStatus.ERROR, (f"{driver.what} returned a non-finite command at "
                                        f"{where_text(t, cars.x[j])}: {U[1, j]}")
    return U, RunStatus.OK, ""


def _outcome(scenario: Scenario, ctrl, cstate, status, message: str, t: float, cars: "_Cars",
             rows: "_Rows", infos, acc, x_first, looped: bool, wall0: float) -> RunOutcome:
    """The ended run's outcome: its last instant in the trace, the metrics from the
    accumulators, the controller's summary and info columns, the trace frame."""
    if not rows.t or rows.t[-1] != t:  # the last instant
        rows.add(t, cars, cars.u[0], infos, np.full(NU, np.nan) if looped else None)
    other = cars.n == 2
    result = run_metrics.from_accumulators(
        acc, x_first, cars.x[0], dt_s=plant.DT_PLANT_S,
        lane_half_width_m=scenario.lane_half_width_m, abort_lat_err_m=scenario.abort_lat_err_m,
        other=other,
    )
    status, message, summary = controller_summary(ctrl, cstate, status, message)
    info, status, message = info_trace(ctrl, info_columns(rows.info, raw=True), status, message)
    result["wall_time_s"] = math.nan  # set below, once the trace is built
    result["status"] = status.value
    result.update(summary)
    trace = trace_frame(
        np.asarray(rows.t), np.asarray(rows.x), np.asarray(rows.x_st), np.asarray(rows.u),
        np.asarray(rows.mu), info, scenario,
        np.asarray(rows.x_o) if other else None, info_columns(rows.info_o) if other else None,
    )
    for name, column in info_columns(rows.loop).items():
        trace[name] = column
    result["wall_time_s"] = time.perf_counter() - wall0
    return RunOutcome(status=status, message=message, metrics=result, trace=trace,
                      final_state=cstate)
