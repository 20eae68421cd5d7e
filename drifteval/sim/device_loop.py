"""The device loop: a controller that can run on the device (``controller.device_policy()``
returns a pure JAX step, as the ESC's does: :mod:`drifteval.control.esc_jax`) runs the whole run
as one compiled ``while_loop`` (:func:`_device_run`), and a batch of such runs as one vmapped
call (:func:`run_device`); a finished run's lane is frozen while the others go on."""

from __future__ import annotations

import math
import time
from functools import partial
from itertools import accumulate
from typing import Any, NamedTuple

import numpy as np

from drifteval._jax import jax, jnp
from drifteval._precompiled import precompiled
from drifteval._pytree import pack as _pack
from drifteval._pytree import unpack as _unpack
from drifteval.scenario import loop_jax
from drifteval.scenario.scenarios import Scenario
from drifteval.sim import metrics as run_metrics
from drifteval.sim import plant
from drifteval.sim.outcome import (LOOP_COLUMNS, MEAS_INDEX, RunOutcome, controller_summary,
                                   diverged_message, end_message, info_trace, never_ran,
                                   trace_frame, where_text)
from drifteval.sim.period import (DIVERGED_EGO, DIVERGED_OTHER, METRIC_LIMITS, NU, NX, RUNNING,
                                  LoopPeriod, integrate, loop_inputs)
from drifteval.sim.start import initial_input, initial_state, input_limits_jax, run_limits
from drifteval.sim.status import RunStatus
from drifteval.vehicle import double_track as dt
from drifteval.vehicle import single_track

# How a device run ended (its lane status).
_END_RUNNING, _END_EVENT, _END_TIME, _END_NONFINITE = 0, 1, 2, 3


class _Lane(NamedTuple):
    """One run's loop state in :func:`_device_run` (each leaf has a leading batch axis)."""

    x: jax.Array  # (15,) plant state
    u: jax.Array  # (6,) input applied now
    t: jax.Array
    end: jax.Array  # _END_* code
    code: jax.Array  # the event code of the last period (integrate)
    i_stop: jax.Array
    acc: jax.Array  # (N_ACC,)
    cstate: Any  # the controller's state
    info: jax.Array  # (n_info,) the last step's info
    n_rows: jax.Array  # trace rows written
    u_bad: jax.Array  # (6,) a non-finite command end
    loop: Any = None  # a real loop's state: (command queue or None, actuator state (6,))


class _RowColumns(NamedTuple):
    """Where each part of a device run's trace row is (as :func:`_lane_period` writes it):
    ``[t (1), x (15), x_st (9), u (6), mu (4), info (n_info)]``, the instant, the plant state,
    its single-track image, the input applied, the wheel frictions and the policy's info, and
    in a real loop ``[command (6), measured (6)]`` (:data:`LOOP_COLUMNS`). ``t`` is a column,
    the others are slices of columns; ``n``: the row's length."""

    t: int
    x: slice
    x_st: slice
    u: slice
    mu: slice
    info: slice
    loop: slice
    n: int

    @classmethod
    def of(cls, n_info: int, looped: bool) -> "_RowColumns":
        sizes = (NX, single_track.NX, NU, 4, n_info, len(LOOP_COLUMNS) if looped else 0)
        ends = list(accumulate(sizes, initial=1))
        return cls(0, *(slice(a, b) for a, b in zip(ends[:-1], ends[1:])), n=ends[-1])


def _rows_bucket(n: int) -> int:
    """Trace buffer rows: 4096 (every run of Table I at 10 Hz: 213 s at 15 m/s), or the next
    power of two, so one compiled shape serves nearly every run and a batch's program does not
    depend on which runs it holds."""
    return max(4096, 1 << (int(n) - 1).bit_length())


def _lane_period(policy, loop: loop_jax.LoopStatic | None, n_steps: int, k, p, env, lim,
                 t_limit, cdata, ldata, lane: _Lane):
    """One control period of one lane of :func:`_device_run` (vmapped over the lanes): the
    policy's command (from the measurement through the real loop, if any), ``n_steps`` plant
    steps, and the lane moved on: ``(moved lane, its trace row (:class:`_RowColumns`), whether
    the command was finite)``."""
    dt_period = plant.DT_PLANT_S * n_steps
    dt_plant = plant.DT_PLANT_S
    x, t, u_app = lane.x, lane.t, lane.u
    x_st = dt.to_single_track(p, x)
    mu = plant.wheel_mu(p, env, x)
    if loop is None:
        u0, u1, cstate, info = policy.step(cdata, lane.cstate, x, u_app)
    else:
        x_m, x_st_m, u_m = loop_jax.measure(loop, ldata, p, x, u_app, k)
        u0, u1, cstate, info = policy.step(cdata, lane.cstate, x_m, u_m)
    finite = jnp.all(jnp.isfinite(u0)) & jnp.all(jnp.isfinite(u1))
    lo, hi = input_limits_jax(p)
    u0c, u1c = jnp.minimum(jnp.maximum(u0, lo), hi), jnp.minimum(jnp.maximum(u1, lo), hi)
    envs = plant.Env(env.knots_s, env.knots_kappa,
                     jax.tree_util.tree_map(lambda a: a[None], env.friction))
    if loop is None:
        row = jnp.concatenate([t[None], x, x_st, u0c, mu, info])
        x_stop, code, i_stop, acc = integrate(p, envs, lim, x[None], u0c[None], u1c[None],
                                               lane.acc, n_steps)
        lane_loop = None
    else:
        queue, a = lane.loop
        if loop.queue:
            queue = loop_jax.push(loop, ldata, queue, k, u0c, u1c)
        lp = LoopPeriod(loop, ldata, queue, a, k * n_steps)
        u_now = loop_inputs(p, lp, a, u0c[None], u1c[None], 0.0, n_steps)[0][0]
        seen = jnp.stack([x_st_m[i] for i in MEAS_INDEX])
        row = jnp.concatenate([t[None], x, x_st, u_now, mu, info, u1c, seen])
        x_stop, code, i_stop, acc, a, u_stop = integrate(
            p, envs, lim, x[None], u0c[None], u1c[None], lane.acc, n_steps, lp)
        lane_loop = (queue, a)
    running = code == RUNNING
    bad = (code == DIVERGED_EGO) | (code == DIVERGED_OTHER)
    t_event = jnp.where(bad, t + dt_plant * i_stop, t + dt_plant * (i_stop + 1.0))
    t_new = jnp.where(running, t + dt_period, t_event)
    if loop is None:
        u_event = jnp.where(bad, u_app, u0c + (i_stop + 1.0) / n_steps * (u1c - u0c))
        u_new = jnp.where(running, u1c, u_event)
    else:
        u_new = jnp.where(bad & ~running, u_app, u_stop)
    end = jnp.where(running, jnp.where(t_new >= t_limit - 1e-9, _END_TIME, _END_RUNNING),
                    _END_EVENT)
    end = jnp.where(finite, end, _END_NONFINITE)
    moved = _Lane(x=x_stop[0], u=u_new, t=t_new, end=end, code=code, i_stop=i_stop,
                  acc=acc, cstate=cstate, info=info, n_rows=lane.n_rows, u_bad=u1,
                  loop=lane_loop)
    return moved, row, finite


def _frozen(lanes: _Lane, moved: _Lane, alive, ok, finite) -> dict[str, Any]:
    """The fields but ``n_rows`` of the lanes after a period, ``moved`` where they move on: a
    finished lane (not ``alive``) keeps all of its own; a lane whose command was not
    ``finite`` ends there, keeping its state but taking the end, the controller's state and
    info, and the bad command (``ok``: alive and finite)."""

    def pick(mask, new, old):
        m = mask.reshape(mask.shape + (1,) * (new.ndim - 1))
        return jnp.where(m, new, old)

    keep = {name: ok for name in ("x", "u", "t", "code", "i_stop", "acc", "loop")}
    keep.update(end=alive, cstate=alive, info=alive, u_bad=alive & ~finite)
    return {name: jax.tree_util.tree_map(partial(pick, keep[name]), getattr(moved, name),
                                         getattr(lanes, name))
            for name in _Lane._fields if name != "n_rows"}


@precompiled(static_argnames=("layout", "policy", "n_steps", "max_rows", "trace_every", "loop"))
def _device_run(data, max_periods, layout, policy, n_steps: int, max_rows: int,
                trace_every: int, loop: loop_jax.LoopStatic | None = None):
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
    n_cols = _RowColumns.of(n_info, loop is not None).n

    def lane_init(p, lim, x0, cdata):
        return run_metrics.init_accumulators(x0, lim[METRIC_LIMITS], p), policy.init(cdata)

    acc, cstate = jax.vmap(lane_init)(p, lim, x0, cdata)
    zeros_i = jnp.zeros(n_batch, dtype=jnp.int32)
    lane_loop = None
    if loop is not None:
        queue = jax.vmap(partial(loop_jax.initial_queue, loop))(u_init) if loop.queue else None
        lane_loop = (queue, u_init)
    lanes = _Lane(x=x0, u=u_init, t=jnp.zeros(n_batch), end=zeros_i, code=zeros_i,
                  i_stop=jnp.zeros(n_batch), acc=acc, cstate=cstate,
                  info=jnp.zeros((n_batch, n_info)), n_rows=zeros_i,
                  u_bad=jnp.zeros((n_batch, NU)), loop=lane_loop)
    trace = jnp.zeros((max_rows + 1, n_batch, n_cols))

    period = partial(_lane_period, policy, loop, n_steps)

    def body(carry):
        k, lanes, trace = carry
        moved, row, finite = jax.vmap(partial(period, k))(p, env, lim, t_limit, cdata, ldata,
                                                          lanes)
        alive = lanes.end == _END_RUNNING
        ok = alive & finite
        new = _frozen(lanes, moved, alive, ok, finite)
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


class _DeviceBatch(NamedTuple):
    """The runs of one :func:`_device_run` call: ``data: (B, n)`` each run's packed ``(params,
    env, lim, t_limit, x0, u0, policy data[, loop data])`` of one ``layout``, their real loop's
    static part (None: the ideal loop) and the control periods the longest may take."""

    data: np.ndarray
    layout: tuple
    static: loop_jax.LoopStatic | None
    max_periods: int


def _pack_batch(scenarios: list[Scenario], devices: list, n_sub: int) -> _DeviceBatch:
    """:class:`_DeviceBatch` of the runs ``scenarios`` with device data ``devices[i][1]``; a
    scenario given twice (a padding lane) is packed once. Raises if the runs' shapes differ."""
    packed, layouts, statics = [], set(), set()
    max_periods = 0
    done: dict[int, np.ndarray] = {}
    for sc, (_, cdata) in zip(scenarios, devices):
        if id(sc) not in done:
            params = sc.vehicle
            env = plant.make_env(sc.road, sc.friction, e_ref_m=sc.e_ref_m)
            tree = (params, env, run_limits(sc), np.asarray(sc.time_limit_s, dtype=float),
                    initial_state(sc, params), initial_input(sc, params), cdata)
            loop = loop_jax.loop_parts(sc.loop, params.ideal_actuators, n_sub)
            statics.add(None if loop is None else loop[0])
            done[id(sc)], layout = _pack(tree if loop is None else (*tree, loop[1]))
            layouts.add(layout)
        packed.append(done[id(sc)])
        max_periods = max(max_periods, int(sc.time_limit_s / sc.control_period_s) + 2)
    if len(layouts) != 1 or len(statics) != 1:
        raise ValueError("runs of one device batch must share their shapes (road knots, loop)")
    return _DeviceBatch(np.stack(packed), layouts.pop(), statics.pop(), max_periods)


def run_device(scenarios: list[Scenario], devices: list, trace_every: int, wall0: float,
                ctrls: list, n_runs: int | None = None) -> list[RunOutcome]:
    """Runs of device controllers ``devices[i] = (policy, data)`` (one policy) of the
    controllers ``ctrls`` as one call. Only the first ``n_runs`` (default: all) are outcomes,
    the other lanes pad the call to its compiled width; each outcome's ``wall_time_s`` is an
    equal share, among those ``n_runs``, of the call's wall time since ``wall0`` (the padding's
    cost and the outcomes' own making included)."""
    n_runs = len(scenarios) if n_runs is None else n_runs
    policy = devices[0][0]
    n_sub = int(round(scenarios[0].control_period_s / plant.DT_PLANT_S))
    batch = _pack_batch(scenarios, devices, n_sub)
    need = batch.max_periods // trace_every + 2 if trace_every else 1
    out = _device_run(jnp.asarray(batch.data), batch.max_periods, layout=batch.layout,
                      policy=policy, n_steps=n_sub, max_rows=_rows_bucket(need),
                      trace_every=int(trace_every), loop=batch.static)
    lanes, trace, x_st_end, mu_end = jax.device_get(out)
    columns = _RowColumns.of(len(policy.info_keys), batch.static is not None)
    outcomes = []
    for b, sc in enumerate(scenarios[:n_runs]):
        lane = jax.tree_util.tree_map(lambda a: a[b], lanes)
        rows = _lane_rows(trace[:, b, :], lane, x_st_end[b], mu_end[b])
        outcomes.append(_lane_outcome(sc, ctrls[b], policy, lane, rows, columns))
    wall = (time.perf_counter() - wall0) / n_runs
    for outcome in outcomes:
        outcome.metrics["wall_time_s"] = wall
    return outcomes


def _lane_end(sc: Scenario, lane: _Lane, t: float, x: np.ndarray) -> tuple[RunStatus, str]:
    """How the device run of ``sc`` ended, from its final ``lane`` (at ``t``, state ``x``)."""
    end, code = int(lane.end), int(lane.code)
    if end == _END_NONFINITE:
        return RunStatus.ERROR, (f"controller returned a non-finite command at {where_text(t, x)}: "
                                 f"{np.asarray(lane.u_bad)}")
    if end == _END_EVENT and code in (DIVERGED_EGO, DIVERGED_OTHER):
        # t, x: the last finite state, one plant step before
        return RunStatus.DIVERGED, diverged_message(code, t + plant.DT_PLANT_S, t, x)
    if end == _END_EVENT:
        return RunStatus.OK, end_message(x, t, sc.s_end_m, sc.abort_lat_err_m)
    return RunStatus.OK, f"time limit {sc.time_limit_s:g} s reached at {where_text(t, x)}"


def _lane_rows(trace: np.ndarray, lane: _Lane, x_st: np.ndarray, mu: np.ndarray) -> np.ndarray:
    """A lane's trace rows ``(n, n_cols)`` from its buffer ``trace: (max_rows + 1, n_cols)``,
    with its last instant (single-track state ``x_st``, frictions ``mu``) if not recorded."""
    t = float(lane.t)
    rows = trace[: int(lane.n_rows), :]
    if rows.shape[0] == 0 or rows[-1, 0] != t:  # the last instant
        last = np.concatenate([[t], lane.x, x_st, lane.u, mu, lane.info])
        last = np.concatenate([last, np.full(rows.shape[1] - last.size, np.nan)])
        rows = np.concatenate([rows, last[None]], axis=0)
    return rows


def _lane_outcome(sc: Scenario, ctrl, policy, lane: _Lane, rows: np.ndarray,
                  columns: _RowColumns) -> RunOutcome:
    """The outcome of the device run of ``sc`` from its final ``lane`` and trace ``rows``
    (its ``wall_time_s`` NaN: the call's share is set once all its outcomes are made)."""
    x, t = np.asarray(lane.x), float(lane.t)
    status, message = never_ran(*_lane_end(sc, lane, t, x), t, sc.control_period_s)
    info = {key: rows[:, columns.info.start + j] for j, key in enumerate(policy.info_keys)}
    info, status, message = info_trace(ctrl, info, status, message)
    frame = trace_frame(rows[:, columns.t], rows[:, columns.x], rows[:, columns.x_st],
                         rows[:, columns.u], rows[:, columns.mu], info, sc)
    for name, j in zip(LOOP_COLUMNS, range(columns.loop.start, columns.loop.stop)):
        frame[name] = rows[:, j]
    result = run_metrics.from_accumulators(
        lane.acc, initial_state(sc, sc.vehicle), x, dt_s=plant.DT_PLANT_S,
        lane_half_width_m=sc.lane_half_width_m, abort_lat_err_m=sc.abort_lat_err_m,
        other=False,
    )
    status, message, summary = controller_summary(ctrl, lane.cstate, status, message,
                                        summary_of=policy.summary)
    result["wall_time_s"] = math.nan
    result["status"] = status.value
    result.update(summary)
    return RunOutcome(status=status, message=message, metrics=result, trace=frame,
                      final_state=lane.cstate)
