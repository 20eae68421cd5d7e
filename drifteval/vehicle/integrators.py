"""Integrators as small higher-order functions (after trajax/integrators.py).

``f(x, u) -> xdot``; ``x: (n,)``, ``u: (m,)``.
"""

from __future__ import annotations

from typing import Callable

from drifteval._jax import jax, jnp


def rk4(f: Callable, dt: float) -> Callable:
    """Classic 4th-order Runge-Kutta step ``(x, u) -> x_next`` with ``u`` held over the step."""

    def step(x, u):
        k1 = f(x, u)
        k2 = f(x + 0.5 * dt * k1, u)
        k3 = f(x + 0.5 * dt * k2, u)
        k4 = f(x + dt * k3, u)
        return x + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)

    return step


def rk4_foh_step(g: Callable, hold: Callable, x, u_start, u_end, dt: float, k, n_steps: int):
    """Step ``k`` (0-based, float) of :func:`rk4_foh`: one RK4 step of size ``dt`` from ``x``
    with the input on the ramp ``u_start -> u_end`` over ``n_steps`` steps; ``g(x, u, h)`` with
    ``h = hold(x)`` held over the step."""
    t0, th, t1 = k / n_steps, (k + 0.5) / n_steps, (k + 1.0) / n_steps
    u0 = u_start + t0 * (u_end - u_start)
    uh = u_start + th * (u_end - u_start)
    u1 = u_start + t1 * (u_end - u_start)
    return rk4_step3(g, hold, x, u0, uh, u1, dt)


def rk4_step3(g: Callable, hold: Callable, x, u0, uh, u1, dt: float):
    """One RK4 step of size ``dt`` from ``x`` with the input ``u0`` at its start, ``uh`` at its
    middle and ``u1`` at its end; ``g(x, u, h)`` with ``h = hold(x)`` held over the step."""
    h = hold(x)
    k1 = g(x, u0, h)
    k2 = g(x + 0.5 * dt * k1, uh, h)
    k3 = g(x + 0.5 * dt * k2, uh, h)
    k4 = g(x + dt * k3, u1, h)
    return x + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def rk4_foh(f: Callable, x, u_start, u_end, dt: float, n_steps: int, hold: Callable | None = None):
    """Integrate ``n_steps`` RK4 steps of size ``dt`` with the input interpolated linearly from
    ``u_start`` to ``u_end`` over the interval (first-order hold; ZOH when both are equal).

    With ``hold``, ``f`` is ``f(x, u, h)`` and ``h = hold(x)`` is evaluated once at the start of
    each step and held over it (for piecewise-constant data such as friction under a wheel).
    Returns ``(x_end, X)`` with ``X: (n_steps, n)`` the state after each step.
    """
    g = (lambda x, u, h: f(x, u)) if hold is None else f
    hold = (lambda x: None) if hold is None else hold

    def body(x, k):
        x = rk4_foh_step(g, hold, x, u_start, u_end, dt, k, n_steps)
        return x, x

    return jax.lax.scan(body, x, jnp.arange(n_steps, dtype=jnp.float64))

