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

import math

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


def command_bounds(p: VehicleParams) -> tuple[np.ndarray, np.ndarray]:
    """The commands the actuators take, ``(lo, hi)`` each ``(6,)`` (the closed loop's clip of a
    command: full steering lock, engine torque >= 0, each wheel's brake half its axle's)."""
    bf, br = 0.5 * p.tau_brake_f_max, 0.5 * p.tau_brake_r_max
    lo = np.array([-p.delta_max, 0.0, -bf, -bf, -br, -br], dtype=float)
    hi = np.array([p.delta_max, p.tau_eng_max, 0.0, 0.0, 0.0, 0.0], dtype=float)
    return lo, hi


def held_command_within(p: VehicleParams, a, target, period_s: float, *, rate: bool = True,
                        bounds: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """:func:`held_command_for` that the actuators can carry out: with ``rate``, the steering's
    command inverts its lag and its rate limit together (:func:`_rate_limited_steer_command`);
    with ``bounds = (lo, hi)`` (:func:`command_bounds`) the command is clipped to them, so it
    is the command the car gets (a target beyond them is reached as far as they allow).
    Host-side numpy."""
    c = held_command_for(p, a, target, period_s)
    r, tau = float(p.steer_rate_limit_radps), float(p.steer_tau_s)
    if rate and math.isfinite(r) and tau > 0.0:
        c[0] = _rate_limited_steer_command(float(a[0]), float(target[0]), r, tau, period_s,
                                           float(c[0]))
    if bounds is not None:
        c = np.minimum(np.maximum(c, bounds[0]), bounds[1])
    return c


def _rate_limited_steer_command(a: float, target: float, r: float, tau: float, T: float,
                                c_lag: float) -> float:
    """The held steering command that brings the applied steering from ``a`` to ``target`` in
    ``T`` seconds through the lag ``tau`` and the rate limit ``r`` (``c_lag``: the lag's
    inverse alone).

    Under a held command ``c`` the steering moves at ``r`` while the lag asks for more
    (``|c - a| > r tau``), then follows the lag. The lag's inverse alone asks for its largest
    rate at the period's start, ``|c_lag - a| / tau``: if that is within ``r`` it is exact.
    Otherwise, moving by ``D = |target - a|`` takes a rate-limited phase of ``t1`` and a lagged
    one of ``tau w``, ``t1 + tau w = T``, with ``c = a + r (t1 + tau)`` and
    ``c - r tau exp(-w) = a + D``: ``w + exp(-w) = K = (T + tau - D / r) / tau``, so
    ``w = K + W0(-exp(-K))`` (Lambert's W, principal branch). A target beyond ``r T`` cannot be
    reached in the period: the command keeps the steering at its full rate to the period's end
    (``w = 0``) and no farther."""
    from scipy.special import lambertw  # here: the plant's imports stay without scipy

    D = abs(target - a)
    sign = 1.0 if target >= a else -1.0
    if abs(c_lag - a) <= r * tau:
        return c_lag
    if D >= r * T:
        return a + sign * r * (T + tau)
    K = (T + tau - D / r) / tau  # > 1
    v = complex(lambertw(max(-math.exp(-K), -math.exp(-1.0)))).real
    w = min(max(K + v, 0.0), T / tau) if math.isfinite(v) else 0.0
    return a + sign * r * (T + tau - tau * w)
