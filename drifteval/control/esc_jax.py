"""The ESC baseline of :mod:`drifteval.control.esc` as a pure JAX step, for runs on the device.

The same law, operation for operation (see that module's docstring for what the controller
sees and does): lookahead lane keeping with brush-tyre curvature feedforward, cruise control in
the ACC envelope, the yaw-rate ESC filter, steering and engine-restore rate limits. Written as

    init(c) -> state,   step(c, state, x_plant, u_applied) -> (u_start, u_end, state, info)

with ``c`` an :class:`ESCData` (the car, the gains' numbers and the scenario's numbers, all
traced: a new car, gain or speed never recompiles) and the switches of :class:`ESCPolicy`
static. ``x_plant: (15,)`` the plant state, ``u_applied: (6,)`` the input applied now,
``info: (9,)`` in the order of :data:`drifteval.control.esc_gains.INFO_KEYS`. The closed loop
runs a whole ESC run as one compiled loop and a batch of runs as one call
(:func:`drifteval.sim.closed_loop.run_batch`).

Round-off: ``np.interp`` becomes ``jnp.interp`` and numpy's ``tanh``/``**`` XLA's, so a step
agrees with :meth:`ESCController.step` to the last few bits, not bit for bit
(``tests/test_perf_equivalence.py``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from drifteval._jax import jax, jnp
from drifteval.control.esc_gains import FL, FR, INFO_KEYS, RL, RR, ESCGains
from drifteval.vehicle import double_track as dt
from drifteval.vehicle.single_track import drag_force
from drifteval.vehicle.params import VehicleParams

# Gains that are numbers (traced); the switches are ESCPolicy's (static).
_GAIN_NUMBERS = ("x_la_m", "k_lk_radpm", "k_speed_Npmps", "a_max_mps2", "a_min_mps2",
                 "yaw_threshold_radps", "k_esc_Nm_per_radps", "engine_restore_Nm_per_s",
                 "ff_max_utilisation")


class ESCData(NamedTuple):
    """Everything the step reads that is not its memory: the car, the gains' numbers
    (:data:`_GAIN_NUMBERS` order, then the exit threshold; 0 when unused), the road's curvature
    knots ``(K,)`` and the scenario's ``[v_ref, e_ref, period, mu_nominal]``."""

    params: VehicleParams
    gains: jax.Array  # (10,)
    knots_s: jax.Array
    knots_kappa: jax.Array
    scenario: jax.Array  # (4,)


class ESCJaxState(NamedTuple):
    u_prev: jax.Array  # (6,) last command end (valid when has_prev)
    has_prev: jax.Array  # bool: False before the first step (take the applied input)
    intervention_time_s: jax.Array
    first_intervention_s_m: jax.Array  # nan until the first intervention
    active: jax.Array  # bool, intervening at the last step


@dataclass(frozen=True)
class ESCPolicy:
    """The static part of an ESC (its switches); hashable, a static argument of the jitted
    run. ``data(...)`` builds the traced part."""

    brush_feedforward: bool = True
    sideslip_feedforward: bool = True
    has_exit_threshold: bool = False
    name: str = "esc"
    info_keys: tuple[str, ...] = INFO_KEYS

    @classmethod
    def of(cls, gains: ESCGains) -> "ESCPolicy":
        return cls(bool(gains.brush_feedforward), bool(gains.sideslip_feedforward),
                   gains.yaw_exit_threshold_radps is not None)

    @staticmethod
    def data(params: VehicleParams, gains: ESCGains, scenario) -> ESCData:
        exit_ = gains.yaw_exit_threshold_radps
        numbers = [float(getattr(gains, name)) for name in _GAIN_NUMBERS]
        numbers.append(0.0 if exit_ is None else float(exit_))
        road = scenario.road
        return ESCData(
            params=params,
            gains=np.asarray(numbers, dtype=float),
            knots_s=np.asarray(road.knots_s, dtype=float),
            knots_kappa=np.asarray(road.knots_kappa, dtype=float),
            scenario=np.asarray([scenario.v_ref_mps, scenario.e_ref_m,
                                 scenario.control_period_s, scenario.friction.base_mu],
                                dtype=float),
        )

    def init(self, c: ESCData) -> ESCJaxState:
        return ESCJaxState(
            u_prev=jnp.zeros(dt.NU),
            has_prev=jnp.asarray(False),
            intervention_time_s=jnp.asarray(0.0),
            first_intervention_s_m=jnp.asarray(jnp.nan),
            active=jnp.asarray(False),
        )

    def step(self, c: ESCData, state: ESCJaxState, x_plant, u_applied):
        p = c.params
        x_la, k_lk, k_speed, a_max, a_min, thr, k_esc, restore, ff_max, thr_exit = (
            c.gains[i] for i in range(10)
        )
        v_ref, e_ref, period, mu_nom = (c.scenario[i] for i in range(4))
        s, e, theta = x_plant[dt.IS], x_plant[dt.IE], x_plant[dt.ITHETA]
        vx, r = x_plant[dt.IVX], x_plant[dt.IR]
        delta_meas = u_applied[0]
        kappa = jnp.interp(s, c.knots_s, c.knots_kappa)
        u_prev = jnp.where(state.has_prev, state.u_prev, u_applied)

        # Lane keeping: curvature feedforward + lookahead feedback (no measured sideslip).
        delta_ff, beta_ff = self._feedforward(p, kappa, vx, mu_nom, ff_max)
        e_la = (e - e_ref) + x_la * (theta + beta_ff)
        delta_fb = -k_lk * e_la
        delta_target = jnp.clip(delta_ff + delta_fb, -p.delta_max, p.delta_max)
        max_step = p.delta_rate_max * period
        delta_prev = u_prev[0]
        delta = delta_prev + jnp.clip(delta_target - delta_prev, -max_step, max_step)

        # Cruise control: P on speed plus drag feedforward, in the ACC envelope.
        drag = drag_force(p, vx)
        force = -drag - k_speed * (vx - v_ref)
        force = jnp.clip(force, p.m * a_min, p.m * a_max - drag)
        torque = force * p.R_r
        tau_eng = jnp.minimum(jnp.maximum(torque, 0.0), p.tau_eng_max)
        brake_split = jnp.stack([p.b, p.b, p.a, p.a]) / (2.0 * p.L)
        brakes = brake_split * jnp.minimum(torque, 0.0)

        # ESC: intended yaw rate from the applied steering (paper Sec. VI).
        r_int = delta_meas * vx / (p.L + p.K_us * vx * vx)
        yaw_err = r - r_int
        threshold = thr
        if self.has_exit_threshold:
            threshold = jnp.where(state.active, thr_exit, thr)
        active = jnp.abs(yaw_err) > threshold
        oversteer = r * yaw_err > 0.0
        right = yaw_err > 0.0  # a right-side brake turns the car right (negative yaw moment)
        wheel = jnp.where(oversteer, jnp.where(right, FR, FL), jnp.where(right, RR, RL))
        wheel = jnp.where(active, wheel, -1)
        mode = jnp.where(active, jnp.where(oversteer, 1.0, -1.0), 0.0)
        tau_eng = jnp.where(active, 0.0, tau_eng)
        brakes = jnp.where(jnp.arange(4) == wheel, brakes - k_esc * jnp.abs(yaw_err), brakes)
        brake_max = jnp.stack([p.tau_brake_f_max, p.tau_brake_f_max,
                               p.tau_brake_r_max, p.tau_brake_r_max]) / 2.0
        brakes = jnp.maximum(brakes, -brake_max)
        tau_eng = jnp.minimum(tau_eng, u_prev[1] + restore * period)

        u_end = jnp.concatenate([jnp.stack([delta, tau_eng]), brakes])
        first_s = state.first_intervention_s_m
        first_s = jnp.where(active & jnp.isnan(first_s), s, first_s)
        new_state = ESCJaxState(
            u_prev=u_end,
            has_prev=jnp.asarray(True),
            intervention_time_s=state.intervention_time_s + jnp.where(active, period, 0.0),
            first_intervention_s_m=first_s,
            active=active,
        )
        info = jnp.stack([
            active.astype(float), mode, wheel.astype(float), r_int, yaw_err,
            delta_ff, delta_fb, e_la, force,
        ])
        return u_prev, u_end, new_state, info

    def _feedforward(self, p: VehicleParams, kappa, vx, mu, ff_max):
        """:meth:`ESCController._feedforward`: steady-state steer angle and sideslip."""
        ay = vx * vx * kappa
        fy_f, fy_r = p.m * p.b / p.L * ay, p.m * p.a / p.L * ay
        if self.brush_feedforward:
            tan_f = -_brush_inverse(fy_f, mu * p.Fz_front_static, p.C_f, ff_max)
            tan_r = -_brush_inverse(fy_r, mu * p.Fz_rear_static, p.C_r, ff_max)
        else:
            tan_f, tan_r = -fy_f / p.C_f, -fy_r / p.C_r
        delta_ff = p.L * kappa + tan_r - tan_f
        beta_ff = p.b * kappa + tan_r if self.sideslip_feedforward else 0.0 * kappa
        return delta_ff, beta_ff

    @staticmethod
    def summary(state) -> dict[str, float]:
        """:meth:`ESCController.summary` of a (host) final state."""
        return {
            "esc_intervention_time_s": float(state.intervention_time_s),
            "esc_first_intervention_s_m": float(state.first_intervention_s_m),
        }


def _brush_inverse(fy, mu_fz, C, max_utilisation):
    """:func:`drifteval.control.esc._brush_inverse` in JAX."""
    u = jnp.minimum(jnp.abs(fy) / mu_fz, max_utilisation)
    z = 1.0 - (1.0 - u) ** (1.0 / 3.0)
    return jnp.sign(fy) * 3.0 * mu_fz * z / C
