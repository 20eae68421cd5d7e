"""The closed loop's period programs, shared by the host loop and the device loop.

The cars are one stage, ``(params, env, x, u) -> x`` vmapped over a car axis (the ego, and in S3
the other car). :func:`_integrate` steps every car through one control period at the plant's
1 ms step, tests the stop conditions at every plant step and updates the ego's running metrics
(:mod:`drifteval.sim.metrics`, ``ACC_FIELDS``). The host loop calls it through the jitted
:func:`_period` (ideal loop) or :func:`_period_loop` (the real loop's latency, jitter, sensing and
actuators: :mod:`drifteval.scenario.loop_jax`), with :func:`_start` / :func:`_start_loop` at the
initial states; the device loop (:mod:`drifteval.sim.device_loop`) calls :func:`_integrate` and
:func:`_loop_inputs` inside its own compiled loop.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

from drifteval._jax import jax, jnp
from drifteval._precompiled import precompiled
from drifteval._pytree import unpack_small as _unpack_small
from drifteval.scenario import loop_jax
from drifteval.sim import metrics as run_metrics
from drifteval.sim import plant
from drifteval.vehicle import actuators
from drifteval.vehicle import double_track as dt
from drifteval.vehicle.params import VehicleParams

# Beyond these the state is a numerical blow-up, not a car (|V| is ~3x the top speed).
V_DIVERGED_MPS = 100.0
R_DIVERGED_RADPS = 20.0

# Why a period ended early (the event codes of _integrate).
_RUNNING, _DIVERGED_EGO, _DIVERGED_OTHER, _DONE, _HIT = 0, 1, 2, 3, 4
_LIMITS = ("s_end_m", "abort_lat_err_m", "e_ref_m", "left_edge_m", "right_edge_m")
_NX, _NU, _NACC = dt.NX, dt.NU, run_metrics.N_ACC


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


def _integrate(p: VehicleParams, envs: plant.Env, lim, x, u0, u1, acc, n_steps: int,
               loop=None):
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
                          jax.tree_util.tree_map(lambda a: a[1], envs.friction))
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
            jnp.concatenate([sensed, acc]))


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
                           vec[2 * q + q * _NU : 2 * q * (1 + _NU)].reshape(q, _NU))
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
                                                      loop)
    sensed = _sensed(p, envs, x_stop, u[1, -1])
    meas = loop_jax.measure(static, ldata, p, x_stop[0], u_stop, k + 1)
    return (jnp.concatenate([x_stop.reshape(-1), jnp.stack([code, i_stop])]),
            jnp.concatenate([sensed, acc]), _loop_state_jax(queue, a),
            jnp.concatenate([*meas, u_stop, u_now]))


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
