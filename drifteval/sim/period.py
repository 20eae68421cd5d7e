"""The closed loop's period programs, shared by the host loop and the device loop.

The cars are one stage, ``(params, env, x, u) -> x`` vmapped over a car axis (the ego, and in S3
the other car). :func:`integrate` steps every car through one control period at the plant's
1 ms step, tests the stop conditions at every plant step and updates the ego's running metrics
(:mod:`drifteval.sim.metrics`, ``ACC_FIELDS``). The host loop calls it through the jitted
:func:`advance_period` (ideal loop) or :func:`advance_period_loop` (the real loop's latency,
jitter, sensing and actuators: :mod:`drifteval.scenario.loop_jax`), with :func:`start_period` /
:func:`start_period_loop` at the initial states; the device loop (:mod:`drifteval.sim.device_loop`) calls :func:`integrate` and
:func:`loop_inputs` inside its own compiled loop.
"""

from __future__ import annotations

from collections import namedtuple
from functools import partial
from typing import NamedTuple

import numpy as np

from drifteval._jax import jax, jnp
from drifteval._precompiled import precompiled
from drifteval._pytree import unpack_small as _unpack_small
from drifteval.scenario import loop_jax
from drifteval.sim import metrics as run_metrics
from drifteval.sim import plant
from drifteval.vehicle import actuators
from drifteval.vehicle import double_track as dt
from drifteval.vehicle import single_track as st
from drifteval.vehicle.params import VehicleParams

# Beyond these the state is a numerical blow-up, not a car (|V| is ~3x the top speed).
V_DIVERGED_MPS = 100.0
R_DIVERGED_RADPS = 20.0

# Why a period ended early (the event codes of integrate).
RUNNING, DIVERGED_EGO, DIVERGED_OTHER, DONE, HIT = 0, 1, 2, 3, 4
_LIMITS = ("s_end_m", "abort_lat_err_m", "e_ref_m", "left_edge_m", "right_edge_m")
_LIM = namedtuple("LimitIndex", _LIMITS)(*range(len(_LIMITS)))  # where each is in ``lim``
# The part of ``lim`` the running metrics take (drifteval.sim.metrics.LIMIT_FIELDS).
METRIC_LIMITS = slice(_LIM.e_ref_m, None)
NX, NU, N_ACC = dt.NX, dt.NU, run_metrics.N_ACC


def _diverged_jax(x):
    """Whether plant states ``x: (..., 15)`` are a numerical blow-up, ``(...)``."""
    bad = ~jnp.all(jnp.isfinite(x), axis=-1)
    bad |= jnp.hypot(x[..., dt.IVX], x[..., dt.IVY]) > V_DIVERGED_MPS
    return bad | (jnp.abs(x[..., dt.IR]) > R_DIVERGED_RADPS)


_CAR_AXES = plant.Env(None, None, 0)  # cars share the road, each has its own friction


def _gap(p: VehicleParams, x):
    """Body clearance and overlap of the two cars ``x: (2, 15)``."""
    return run_metrics.rectangle_clearance_jax(run_metrics.body_rectangle_jax(x[0], p),
                                               run_metrics.body_rectangle_jax(x[1], p))


def integrate(p: VehicleParams, envs: plant.Env, lim, x, u0, u1, acc, n_steps: int,
               loop=None):
    """One control period of every car: ``x, u0, u1: (C, 15), (C, 6), (C, 6)`` (C = 1, or 2 with
    the other car), ``acc: (N_ACC,)`` the ego's running metrics, ``lim`` = :data:`_LIMITS`.

    Steps until the first event (a car diverged, the ego reached ``s_end`` or the abort bound,
    the bodies touch); the metrics take every state up to it (a diverged state excluded).
    Returns ``(x_stop (C, 15), code, i_stop, acc)``: the last state taken, the event code
    (``RUNNING`` if none), the 0-based step of the event.

    ``loop``: None for the ideal loop (each car's input its command's ramp), else
    :class:`LoopPeriod`: the ego's input then comes from the command queue and the actuators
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
            ua, uh, ub, a = loop_inputs(p, loop, a, u0, u1, k, n_steps)
            x = step3(envs, x, ua, uh, ub)
        bad_car = _diverged_jax(x)
        bad = jnp.any(bad_car)
        ego = x[0]
        done = ((ego[dt.IS] >= lim[_LIM.s_end_m])
                | (jnp.abs(ego[dt.IE]) > lim[_LIM.abort_lat_err_m]))
        gap, hit = _gap(p, x) if n_cars == 2 else (None, False)
        take = alive & ~bad
        acc = jnp.where(take, run_metrics.accumulate(acc, ego, lim[METRIC_LIMITS], p, gap), acc)
        x_stop = jnp.where(take, x, x_stop)
        event = alive & (bad | done | hit)
        which = jnp.where(bad_car[-1] & (n_cars == 2), DIVERGED_OTHER, DIVERGED_EGO)
        code = jnp.where(event, jnp.where(bad, which, jnp.where(hit, HIT, DONE)), code)
        i_stop = jnp.where(event, k, i_stop)
        out = (x, alive & ~event, acc, x_stop, code, i_stop)
        if loop is not None:
            out += (a, jnp.where(take, ub[0], u_stop))
        return out, None

    carry = (x, jnp.asarray(True), acc, x, jnp.asarray(RUNNING), jnp.asarray(0.0))
    if loop is not None:
        carry += (loop.a, loop.a)
    steps = jnp.arange(n_steps, dtype=jnp.float64)
    final = jax.lax.scan(body, carry, steps)[0]
    _, _, acc, x_stop, code, i_stop = final[:6]
    return (x_stop, code, i_stop, acc) + tuple(final[6:])


class LoopPeriod(NamedTuple):
    """The ego's loop over one period: its static and numeric parts, the command queue (with
    this period's command pushed), its actuator state at the start (the applied input ``(6,)``)
    and the global plant step of the period's start."""

    static: loop_jax.LoopStatic
    data: loop_jax.LoopData
    queue: loop_jax.Queue | None
    a: jax.Array
    g0: jax.Array


def loop_inputs(p: VehicleParams, loop: LoopPeriod, a, u0, u1, k, n_steps: int):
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
                          jax.tree_util.tree_map(lambda a: a[1], envs.friction))
        parts.append(dt.derivative(p, x[1], u_other, plant.kappa_at(env_o, x[1, dt.IS]), mu[1]))
    return jnp.concatenate(parts)


def _split_input(inp, n_cars: int):
    """:func:`advance_period`'s ``inp`` = ``[x (C*15), u0 (C*6), u1 (C*6), acc (N_ACC)]`` (as
    :func:`period_input` packs it) as ``(x (C, 15), u (2, C, 6), acc (N_ACC,))``."""
    x = inp[: n_cars * NX].reshape(n_cars, NX)
    u = inp[n_cars * NX : n_cars * (NX + 2 * NU)].reshape(2, n_cars, NU)
    return x, u, inp[n_cars * (NX + 2 * NU) :]


def period_input(x: np.ndarray, U: np.ndarray, acc: np.ndarray) -> np.ndarray:
    """The host's side of :func:`_split_input`: ``x: (C, 15)``, ``U: (2, C, 6)``, ``acc``."""
    return np.concatenate([x.ravel(), U.ravel(), acc])


def _moved(x_stop, code, i_stop):
    """:func:`advance_period`'s first vector, ``[x_stop (C*15), code, i_stop]``."""
    return jnp.concatenate([x_stop.reshape(-1), jnp.stack([code, i_stop])])


@precompiled(static_argnames=("layout", "n_steps"))
def advance_period(data, inp, layout, n_steps: int):
    """One control period, one dispatch: ``data`` = ``(params, envs, lim)`` in small vectors
    (:func:`_pack_small`), ``inp`` = ``[x (C*15), u0 (C*6), u1 (C*6), acc (N_ACC)]``. Returns
    two small vectors, ``[x_stop (C*15), code, i_stop]`` and ``[sensed (:func:`_sensed`), acc]``
    (in one, S3's would be 73 doubles: too large for XLA to run the program inline); the host
    reads them as a :class:`PeriodEnd`."""
    p, envs, lim = _unpack_small(data, layout)
    x, u, acc = _split_input(inp, envs.friction.base_mu.shape[0])
    x_stop, code, i_stop, acc = integrate(p, envs, lim, x, u[0], u[1], acc, n_steps)
    sensed = _sensed(p, envs, x_stop, u[1, -1])
    return _moved(x_stop, code, i_stop), jnp.concatenate([sensed, acc])


@precompiled(static_argnames=("layout",))
def start_period(data, x, u_other, layout):
    """At the initial states ``x: (C, 15)``: ``[sensed, acc]`` (see :func:`advance_period`)."""
    p, envs, lim = _unpack_small(data, layout)
    gap = _gap(p, x)[0] if x.shape[0] == 2 else None
    acc = run_metrics.init_accumulators(x[0], lim[METRIC_LIMITS], p, gap)
    return jnp.concatenate([_sensed(p, envs, x, u_other), acc])


# -- the real loop's period (latency, jitter, sensing, actuators: drifteval.scenario.loop) --------


def _split_loop_state(static: loop_jax.LoopStatic, vec):
    q = static.queue
    if not q:
        return None, vec[-NU:]
    queue = loop_jax.Queue(vec[:q], vec[q : 2 * q], vec[2 * q : 2 * q + q * NU].reshape(q, NU),
                           vec[2 * q + q * NU : 2 * q * (1 + NU)].reshape(q, NU))
    return queue, vec[-NU:]


@precompiled(static_argnames=("layout", "n_steps", "static"))
def advance_period_loop(data, inp, lin, layout, n_steps: int, static: loop_jax.LoopStatic):
    """:func:`advance_period` with the ego's real loop: ``data`` also holds the loop's numbers,
    ``lin`` = ``[loop state (:func:`loop_state`), k]`` with ``k`` the control step whose command
    ``inp`` carries. Returns :func:`advance_period`'s two vectors, the new loop state and
    ``[x_plant, x_st, u_applied]`` as the controller measures them at the period's end (control step
    ``k + 1``), followed by the ego's input at the end of the last step taken and at the
    period's start ``(6,)`` each."""
    p, envs, lim, ldata = _unpack_small(data, layout)
    x, u, acc = _split_input(inp, envs.friction.base_mu.shape[0])
    k = lin[-1]
    queue, a = _split_loop_state(static, lin[:-1])
    if queue is not None:
        queue = loop_jax.push(static, ldata, queue, k, u[0, 0], u[1, 0])
    loop = LoopPeriod(static, ldata, queue, a, k * n_steps)
    u_now = loop_inputs(p, loop, a, u[0], u[1], 0.0, n_steps)[0][0]
    x_stop, code, i_stop, acc, a, u_stop = integrate(p, envs, lim, x, u[0], u[1], acc, n_steps,
                                                      loop)
    sensed = _sensed(p, envs, x_stop, u[1, -1])
    meas = loop_jax.measure(static, ldata, p, x_stop[0], u_stop, k + 1)
    return (_moved(x_stop, code, i_stop), jnp.concatenate([sensed, acc]),
            loop_state(queue, a), jnp.concatenate([*meas, u_stop, u_now]))


def loop_state(queue, a):
    parts = [] if queue is None else [jnp.ravel(leaf) for leaf in queue]
    return jnp.concatenate([*parts, a])


@precompiled(static_argnames=("layout", "static"))
def start_period_loop(data, x, u, layout, static: loop_jax.LoopStatic):
    """:func:`start_period` with the ego's real loop (``u: (C, 6)`` the initial inputs): ``[sensed,
    acc]`` and the ego's measurement at control step 0, ``[x_plant, x_st, u_applied]``."""
    p, envs, lim, ldata = _unpack_small(data, layout)
    gap = _gap(p, x)[0] if x.shape[0] == 2 else None
    acc = run_metrics.init_accumulators(x[0], lim[METRIC_LIMITS], p, gap)
    meas = loop_jax.measure(static, ldata, p, x[0], u[0], 0)
    return jnp.concatenate([_sensed(p, envs, x, u[-1]), acc]), jnp.concatenate(meas)


# -- the period programs' vectors as the host reads them ------------------------------------------


class HostView(NamedTuple):
    """What the host reads at the cars' states: the second vector of :func:`advance_period` (and of
    :func:`start_period`), ``[sensed (:func:`_sensed`), acc]``, by name; ``C`` cars, the ego first.

    ``x_st: (9,)``: the ego's single-track state (``double_track.to_single_track``).
    ``mu: (C, 4)``: every car's wheel frictions, fl, fr, rl, rr.
    ``xdot_other: (15,)``: the other car's state derivative under its input (its sensed
    accelerations); None without another car.
    ``acc: (N_ACC,)``: the ego's running metrics (:data:`drifteval.sim.metrics.ACC_FIELDS`).
    """

    x_st: np.ndarray
    mu: np.ndarray
    xdot_other: np.ndarray | None
    acc: np.ndarray

    @classmethod
    def unpack(cls, vec: np.ndarray, n_cars: int) -> "HostView":
        sensed, acc = vec[:-N_ACC], vec[-N_ACC:]
        i_mu, i_xdot = st.NX, st.NX + 4 * n_cars
        return cls(x_st=sensed[:i_mu], mu=sensed[i_mu:i_xdot].reshape(n_cars, 4),
                   xdot_other=sensed[i_xdot:] if n_cars == 2 else None, acc=acc)


class Measured(NamedTuple):
    """What the ego's controller measures in a real loop, by name (the vector of
    :func:`drifteval.scenario.loop_jax.measure`'s three parts): ``x_plant: (15,)``, ``x_st:
    (9,)``, ``u_applied: (6,)``."""

    x_plant: np.ndarray
    x_st: np.ndarray
    u_applied: np.ndarray

    @classmethod
    def unpack(cls, vec: np.ndarray) -> "Measured":
        """From ``[x_plant, x_st, u_applied, ...]`` (what follows them is not read)."""
        i_st, i_u = NX, NX + st.NX
        return cls(x_plant=vec[:i_st], x_st=vec[i_st:i_u], u_applied=vec[i_u : i_u + NU])


class PeriodEnd(NamedTuple):
    """One control period as the host reads it: :func:`advance_period`'s two vectors (with a real
    loop :func:`advance_period_loop`'s four) by name (:meth:`unpack`); ``C`` cars, the ego first.

    ``x: (C, 15)``: every car's state after the last plant step taken (the step before a
    blow-up: a diverged state is never taken).
    ``code: int``: why the period ended, ``RUNNING`` if it ran to its end, else
    ``DIVERGED_EGO``, ``DIVERGED_OTHER``, ``DONE`` (the ego reached ``s_end`` or the abort
    bound) or ``HIT`` (the bodies touch).
    ``i_stop: int``: the 0-based plant step of that event in the period (0 if none).
    ``view``: :class:`HostView` at ``x``.
    ``loop_state: (n_loop,)``: the real loop's state after the period (:func:`loop_state`:
    the command queue flattened, then the ego's actuator state ``(6,)``).
    ``measured``: :class:`Measured` at the period's end (control step ``k + 1``).
    ``u_stop: (6,)``: the ego's applied input at the end of the last plant step taken.
    ``u_now: (6,)``: the ego's applied input at the period's start.
    The last four are None in the ideal loop.
    """

    x: np.ndarray
    code: int
    i_stop: int
    view: HostView
    loop_state: np.ndarray | None = None
    measured: Measured | None = None
    u_stop: np.ndarray | None = None
    u_now: np.ndarray | None = None

    @classmethod
    def unpack(cls, n_cars: int, moved, view, loop_state=None, meas=None) -> "PeriodEnd":
        """From the period program's outputs (``loop_state, meas`` only with a real loop)."""
        moved = np.asarray(moved)
        n_x = n_cars * NX
        end = cls(x=moved[:n_x].reshape(n_cars, NX), code=int(moved[n_x]),
                  i_stop=int(moved[n_x + 1]), view=HostView.unpack(np.asarray(view), n_cars))
        if meas is None:
            return end
        meas = np.asarray(meas)  # [x_plant, x_st, u_applied, u_stop, u_now]
        return end._replace(loop_state=np.asarray(loop_state), measured=Measured.unpack(meas),
                            u_stop=meas[-2 * NU : -NU], u_now=meas[-NU:])
