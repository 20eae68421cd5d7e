"""Brush tyre, eqs. (2)-(4): the checks a tyre engineer would make."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from drifteval.vehicle import tire

MU, FZ, C = 0.4, 5000.0, 60_000.0
SIGMA_SL = 3 * MU * FZ / C


def test_total_force_rises_monotonically_to_exactly_mu_fz_and_stays():
    sigma = jnp.linspace(0.0, 3 * SIGMA_SL, 3001)
    F = np.asarray(tire.total_force(sigma, MU, FZ, C))
    assert np.all(np.diff(F) >= -1e-9)
    below = np.asarray(sigma) < SIGMA_SL
    assert np.all(np.diff(F[below]) > 0)
    assert float(tire.total_force(SIGMA_SL, MU, FZ, C)) == pytest.approx(MU * FZ, rel=1e-12)
    np.testing.assert_allclose(F[~below], MU * FZ, rtol=1e-12)
    assert F.max() <= MU * FZ * (1 + 1e-12)


def test_initial_slope_is_the_stiffness_and_saturation_is_smooth():
    dF = jax.grad(lambda s: tire.total_force(s, MU, FZ, C))
    assert float(dF(1e-9)) == pytest.approx(C, rel=1e-6)
    # zero slope on both sides of the saturation point: C^1 continuity
    assert abs(float(dF(SIGMA_SL * (1 - 1e-6)))) < 1e-3 * C
    assert float(dF(SIGMA_SL * (1 + 1e-6))) == 0.0


def test_force_opposes_slip_and_is_isotropic():
    rng = np.random.default_rng(0)
    lam = rng.uniform(-0.5, 0.5, 500)
    tan_a = rng.uniform(-0.5, 0.5, 500)
    Fx, Fy = tire.forces(lam, tan_a, MU, FZ, C)
    Fx, Fy = np.asarray(Fx), np.asarray(Fy)
    # Fx pulls toward the slip ratio's sign (driving), Fy opposes the slip angle
    assert np.all(Fx * lam >= 0) and np.all(Fy * tan_a <= 0)
    # force vector is parallel to (lam, -tan_a): isotropic brush
    np.testing.assert_allclose(Fx * (-tan_a) - Fy * lam, 0.0, atol=1e-6)
    # magnitude depends on the combined slip only
    sigma = np.sqrt(lam**2 + tan_a**2)
    rot = tire.forces(sigma, 0.0, MU, FZ, C)[0]
    np.testing.assert_allclose(np.hypot(Fx, Fy), np.asarray(rot), rtol=1e-6)


def test_finite_and_zero_at_zero_slip_and_continuous_around_it():
    Fx, Fy = tire.forces(0.0, 0.0, MU, FZ, C)
    assert float(Fx) == 0.0 and float(Fy) == 0.0
    g = jax.jacfwd(lambda z: jnp.stack(tire.forces(z[0], z[1], MU, FZ, C)))(jnp.zeros(2))
    assert np.all(np.isfinite(np.asarray(g)))
    Fx_small, _ = tire.forces(1e-4, 0.0, MU, FZ, C)
    assert float(Fx_small) == pytest.approx(C * 1e-4, rel=1e-2)


def test_broadcasts_per_wheel():
    mu = jnp.array([0.4, 0.1, 0.4, 0.1])
    Fx, _ = tire.forces(jnp.full(4, 1.0), 0.0, mu, FZ, C)
    np.testing.assert_allclose(np.asarray(Fx), np.asarray(mu) * FZ, rtol=1e-9)


def test_slip_denominator_is_floored_at_standstill():
    lam, tan_a = tire.slips(0.0, 0.0, 1.0, 0.368, 2.0)
    assert np.isfinite(float(lam)) and float(lam) == pytest.approx(0.368 / 2.0)
    assert float(tan_a) == 0.0
