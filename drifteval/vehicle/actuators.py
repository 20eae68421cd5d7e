"""Actuator dynamics between a commanded input and the plant input (pure JAX).

Input order as the plant's, ``u: (6,)`` = ``[delta, tau_eng, tau_brake_fl .. tau_brake_rr]``.
The steering follows its command through a first-order lag ``steer_tau_s`` and a rate limit
``steer_rate_limit_radps``; the engine and brake torques through a first-order lag
``torque_tau_s`` (:class:`drifteval.vehicle.params.VehicleParams`; 0 s and an infinite rate
are ideal). One plant step at a time, with the command linear over the step (the closed loop's
first-order hold): the lag is integrated exactly for a ramp, then the steering's change over
the step is clipped to the rate limit.
"""

from __future__ import annotations

import numpy as np

from drifteval._jax import jnp
from drifteval.vehicle.params import VehicleParams


def time_constants(p: VehicleParams):
    """Lag time constant of each input ``(6,)``."""
    return jnp.stack([p.steer_tau_s] + [p.torque_tau_s] * 5)


def follow(p: VehicleParams, a, c_start, c_end, h: float):
    """The applied input ``(6,)`` after one step of ``h`` seconds from the applied ``a: (6,)``,
    under a command ramping from ``c_start`` to ``c_end`` over the step.

    Exact solution of ``a' = (c - a) / tau`` for ``c(s) = c_start + s (c_end - c_start) / h``:
    ``a(h) = c_end - c' tau + (a - c_start + c' tau) exp(-h / tau)``; ``tau = 0`` gives
    ``a(h) = c_end`` (``exp(-inf) = 0``)."""
    tau = time_constants(p)
    slope_tau = (c_end - c_start) / h * tau
    decay = jnp.exp(-h / tau)
    a_next = c_end - slope_tau + (a - c_start + slope_tau) * decay
    max_step = p.steer_rate_limit_radps * h
    steer = a[0] + jnp.clip(a_next[0] - a[0], -max_step, max_step)
    return a_next.at[0].set(steer)


def held_command_for(p: VehicleParams, a, target, period_s: float) -> np.ndarray:
    """The command ``(6,)``, held over ``period_s``, that brings the lagged actuators from the
    applied input ``a`` to ``target`` at the period's end (the lag's exact inverse:
    ``a(T) = c + (a - c) exp(-T / tau)``; ``tau = 0`` gives ``c = target``). Host-side numpy;
    the rate limit is not inverted (a target beyond it is reached later)."""
    tau = np.array([p.steer_tau_s] + [p.torque_tau_s] * 5, dtype=float)
    with np.errstate(divide="ignore"):
        decay = np.exp(-period_s / tau)
    return (np.asarray(target, dtype=float) - decay * np.asarray(a, dtype=float)) / (1.0 - decay)
