"""Coupled-slip brush tyre (paper eqs. (2)-(4), Pacejka 2005).

Notation: ``lam`` longitudinal slip ratio, ``tan_alpha`` tangent of the slip angle, ``mu``
friction coefficient, ``Fz`` normal load, ``C`` isotropic slip stiffness (N per unit slip).
All functions are pure ``jax.numpy`` and broadcast, so they work per axle or per wheel.

Saturation: with ``sigma = sqrt(lam^2 + tan(alpha)^2)`` already a tan-space slip, the cubic of
eq. (2) reaches ``mu Fz`` with zero slope and zero curvature at ``sigma_sl = 3 mu Fz / C``; the
``arctan`` in the paper's threshold is inconsistent with that and is not used (docs/design.md,
"The tyre's saturation threshold").
"""

from __future__ import annotations

from drifteval._jax import jnp


def total_force(sigma, mu, Fz, C):
    """|F| of eq. (2): rises monotonically to exactly ``mu Fz`` at ``3 mu Fz / C``, flat after."""
    mu_Fz = mu * jnp.maximum(Fz, 1.0)  # a lifted wheel carries (almost) nothing, never negative
    sigma_c = jnp.minimum(sigma, 3.0 * mu_Fz / C)
    return sigma_c * C - (sigma_c * C) ** 2 / (3.0 * mu_Fz) + (sigma_c * C) ** 3 / (27.0 * mu_Fz**2)


def forces(lam, tan_alpha, mu, Fz, C, sigma_eps=1e-6):
    """Longitudinal and lateral force ``(Fx, Fy)`` in the wheel frame, eq. (3).

    ``sigma`` is smoothed by ``sigma_eps`` so ``lam/sigma`` and ``tan_alpha/sigma`` are finite
    (and the forces zero) at zero slip.
    """
    sigma = jnp.sqrt(lam**2 + tan_alpha**2 + sigma_eps**2)
    F = total_force(sigma, mu, Fz, C)
    return lam / sigma * F, -tan_alpha / sigma * F


def slips(v_wx, v_wy, omega, R, v_floor):
    """Slip ratio and tan(slip angle) of a wheel, eq. (4), from its wheel-frame velocity.

    ``v_wx, v_wy``: velocity of the wheel centre along and across the wheel heading; the
    denominator is floored at ``v_floor`` so the slips stay finite at standstill.
    """
    v_ref = jnp.maximum(jnp.abs(v_wx), v_floor)
    return (omega * R - v_wx) / v_ref, v_wy / v_ref
