"""Latency compensation of the MPC: plan from where the car will be when the command acts.

With a loop latency ``L`` (``scenario.loop.latency_s``, the nominal one: the controller does not
know a run's jitter), the command computed from the measurement at ``t`` acts from ``t + L``,
and the commands already sent act in between. As real-time MPCs do (acados' and others'
"delay compensation"), the MPC integrates its own model (eq. (1) at the planning friction)
from the measured state over ``[t, t + L]`` under the inputs those commands will apply
(through the car's actuator lags and rate limit, which it knows as part of the car), and
plans from the predicted state and input. The loop's queue semantics are
:mod:`drifteval.scenario.loop_jax`'s, so the prediction's input is exactly the plant's when the
loop has no jitter.
"""

from __future__ import annotations

from functools import lru_cache
from typing import NamedTuple

import numpy as np

from drifteval._jax import jax, jnp
from drifteval._precompiled import precompiled
from drifteval._pytree import pack_small, unpack_small
from drifteval.control.mpc.ocp import dynamics
from drifteval.scenario import loop_jax
from drifteval.scenario.loop import PLANT_STEP_S, LoopConfig
from drifteval.vehicle import actuators


def heun_step(f, x, u0, u1, h: float):
    """One step of Heun's method (explicit trapezoid), the input ``u0`` at its start and ``u1``
    at its end: half RK4's model evaluations, and at 1 ms inside its stability region even
    for the stiff wheel modes at the slip floor (``h |lambda| < 2``; drifteval.sim.plant)."""
    k1 = f(x, u0, None)
    k2 = f(x + h * k1, u1, None)
    return x + 0.5 * h * (k1 + k2)


def plant_to_st(u6, xp=jnp):
    """Single-track input ``(4,)`` of a plant input ``(6,)`` (axle brake = sum of its wheels);
    ``xp=numpy`` on the host."""
    return xp.stack([u6[0], u6[1], u6[2] + u6[3], u6[4] + u6[5]])


class Compensator(NamedTuple):
    """What the MPC knows of its loop: the queue's shape, the nominal latency in plant steps,
    and the commands it has sent (a queue as the loop's, without jitter, kept on the host)."""

    static: loop_jax.LoopStatic
    data: loop_jax.LoopData
    steps: int  # plant steps of latency
    queue: loop_jax.Queue


def make(loop: LoopConfig | None, ideal_actuators: bool, n_sub: int, u0) -> Compensator | None:
    """The compensator of a scenario's loop, or None if its commands act at once."""
    if loop is None or loop.latency_s <= 0.0:
        return None
    nominal = LoopConfig(latency_s=loop.latency_s)
    static, data = loop_jax.loop_parts(nominal, ideal_actuators, n_sub)
    return Compensator(static, data, nominal.latency_steps,
                       loop_jax.initial_queue(static, u0, xp=np))


def sent(comp: Compensator, k: int, u_start, u_end) -> Compensator:
    """The compensator after the command of control step ``k`` was sent."""
    return comp._replace(queue=loop_jax.push(comp.static, comp.data, comp.queue, float(k),
                                             u_start, u_end, xp=np))


def predict(comp: Compensator, packed, x_st, u_applied, k: int):
    """The state ``(9,)``, the applied plant input ``(6,)`` and the commanded input ``(6,)``
    predicted at the instant control step ``k``'s command acts, from the measured single-track
    state ``x_st`` and applied input ``u_applied`` at control step ``k`` (host arrays);
    ``packed``: the OCP's car, tuning and road in small vectors (:func:`model_of`)."""
    data, layout = packed
    inp = np.concatenate([np.asarray(x_st, dtype=float), np.asarray(u_applied, dtype=float),
                          [float(k)], comp.queue.act, comp.queue.idx])
    out = np.asarray(_predict(data, inp, comp.queue.us.ravel(), comp.queue.ue.ravel(),
                              layout=layout, static=comp.static, steps=comp.steps))
    return out[:9], out[9:15], out[15:21]


@lru_cache(maxsize=64)
def model_of(ocp):
    """``(data, layout)`` of the prediction's model, the OCP's car, tuning and road: small
    vectors on the device (:func:`drifteval._pytree.pack_small`), built once per OCP."""
    flats, layout = pack_small((ocp.vp, ocp.mp, ocp.knots))
    return tuple(jnp.asarray(f) for f in flats), layout


@precompiled(static_argnames=("layout", "static", "steps"))
def _predict(data, inp, us, ue, layout, static, steps: int):
    vp, mp, knots = unpack_small(data, layout)
    q = static.queue
    x, a, k = inp[:9], inp[9:15], inp[15]
    queue = loop_jax.Queue(inp[16 : 16 + q], inp[16 + q : 16 + 2 * q], us.reshape(q, 6),
                           ue.reshape(q, 6))
    g0 = k * static.n_sub

    def f(x, u6, _):
        return dynamics(vp, mp, knots, x, plant_to_st(u6))

    def body(carry, i):
        x, a = carry
        c0, _, c1 = loop_jax.command_on_step(static, queue, g0 + i)  # (start, middle, end)
        if static.actuators:
            a1 = actuators.follow(vp, a, c0, c1, PLANT_STEP_S)
            u0, u1 = a, a1
        else:
            a1, u0, u1 = c1, c0, c1
        x = heun_step(f, x, u0, u1, PLANT_STEP_S)
        return (x, a1), None

    (x, a), _ = jax.lax.scan(body, (x, a), jnp.arange(steps, dtype=jnp.float64))
    command = loop_jax.command_on_step(static, queue, g0 + steps)[0]
    return jnp.concatenate([x, a, command])
