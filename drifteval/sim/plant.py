"""The simulated plant: double-track dynamics on a road with a friction map, integrated by RK4.

``Env`` carries the road's curvature knots and the friction arrays as jax arrays (fixed shapes),
so one compiled ``advance`` serves every scenario and every ice set without retracing.

Step size: the wheel-slip dynamics are stiff at low speed (time constant
``I_w v / (C R^2)``, about 0.3 ms per m/s for one wheel); with the slip denominator floored at
``v_floor = 2 m/s`` the fastest mode is about 0.5 ms (front wheel), so RK4 at 1 ms has
``h |lambda| ~ 1.9``, inside its stability region (2.78) down to standstill
(``tests/test_plant.py`` checks a brake-to-stop and agreement with a 0.25 ms reference).
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple


from drifteval._jax import jax, jnp
from drifteval.scenario.friction import FrictionArrays, FrictionMap, mu_at_jax
from drifteval.scenario.road import Road
from drifteval.scenario.road import kappa_at as road_kappa_at
from drifteval.vehicle import double_track as dt
from drifteval.vehicle.integrators import rk4_foh, rk4_foh_step, rk4_step3
from drifteval.vehicle.params import VehicleParams

DT_PLANT_S = 0.001  # RK4 step of the plant


class Env(NamedTuple):
    """Road and friction as arrays: ``knots_s, knots_kappa: (K,)``, ``friction``."""

    knots_s: jax.Array
    knots_kappa: jax.Array
    friction: FrictionArrays


def make_env(road: Road, friction: FrictionMap, *, e_ref_m: float | None = None) -> Env:
    """The arrays of ``road`` and ``friction``; a patch on one side of the ego lane becomes a
    band of the lane centred at ``e_ref_m`` (the scenario's; default the road's right-lane centre
    ``road.e_ref_m``), ``road.lane_width_m`` wide."""
    return Env(
        jnp.asarray(road.knots_s, dtype=jnp.float64),
        jnp.asarray(road.knots_kappa, dtype=jnp.float64),
        friction.to_arrays(
            e_ref_m=road.e_ref_m if e_ref_m is None else e_ref_m, lane_width_m=road.lane_width_m
        ),
    )


def kappa_at(env: Env, s):
    return road_kappa_at(env.knots_s, env.knots_kappa, s)


def wheel_mu(p: VehicleParams, env: Env, x):
    """Friction under each wheel ``(4,)`` (fl, fr, rl, rr), read at the wheel's own ``(s, e)``:
    a patch on one wheel track gives split mu."""
    ws, we = dt.wheel_se(p, x, kappa_at(env, x[dt.IS]))
    return jnp.concatenate([
        mu_at_jax(env.friction, ws[:2], 1.0, we[:2]),
        mu_at_jax(env.friction, ws[2:], 0.0, we[2:]),
    ])


def wheel_mu_by_s(p: VehicleParams, env: Env, x):
    """As :func:`wheel_mu` by each wheel's ``s`` alone, every patch over the full width: the
    reading before patches had a lateral extent (the benchmark's reference)."""
    ws = dt.wheel_s(p, x, kappa_at(env, x[dt.IS]))
    return jnp.concatenate(
        [mu_at_jax(env.friction, ws[:2], 1.0), mu_at_jax(env.friction, ws[2:], 0.0)]
    )


def rhs(p: VehicleParams, env: Env):
    """``f(x, u, mu) -> xdot`` of the plant in this environment, with the per-wheel friction
    ``mu = wheel_mu(p, env, x)`` read once per step and held over it (friction is piecewise
    constant in ``s``; a step moves the car about 25 mm)."""

    def f(x, u, mu):
        return dt.derivative(p, x, u, kappa_at(env, x[dt.IS]), mu)

    return f


def step(p: VehicleParams, env: Env, x, u_start, u_end, k, n_steps: int, dt_s: float = DT_PLANT_S):
    """Plant step ``k`` (0-based) of a period of ``n_steps`` with the input ramped from
    ``u_start`` to ``u_end``: the state ``(15,)`` one RK4 step after ``x``. Unjitted, for
    composing (the closed loop's period, a vmapped batch of cars); the same arithmetic as
    :func:`advance`."""
    return rk4_foh_step(rhs(p, env), partial(wheel_mu, p, env), x, u_start, u_end, dt_s, k, n_steps)


def step3(p: VehicleParams, env: Env, x, u0, uh, u1, dt_s: float = DT_PLANT_S):
    """One plant step from ``x`` with the input ``u0``, ``uh``, ``u1`` at the step's start,
    middle and end (an input that is not one ramp over the period: the real loop's)."""
    return rk4_step3(rhs(p, env), partial(wheel_mu, p, env), x, u0, uh, u1, dt_s)


@partial(jax.jit, static_argnames=("n_steps",))
def advance(p: VehicleParams, env: Env, x, u_start, u_end, n_steps: int, dt_s: float = DT_PLANT_S):
    """Integrate ``n_steps`` plant steps with the input ramped from ``u_start`` to ``u_end``
    (first-order hold). ``x: (15,)``, ``u_*: (6,)``. Returns the final state ``(15,)``."""
    x_end, _ = rk4_foh(rhs(p, env), x, u_start, u_end, dt_s, n_steps, partial(wheel_mu, p, env))
    return x_end


@partial(jax.jit, static_argnames=("n_steps",))
def advance_trajectory(p, env, x, u_start, u_end, n_steps: int, dt_s: float = DT_PLANT_S):
    """As :func:`advance`, returning every intermediate state ``(n_steps, 15)``."""
    return rk4_foh(rhs(p, env), x, u_start, u_end, dt_s, n_steps, partial(wheel_mu, p, env))[1]
