"""ESC baseline (paper Sec. VI): lane keeping and cruise control (LK-CC) with an ESC safety filter.

Production-like, and deliberately blind to sideslip: the controller reads the lateral offset
``e`` and the BODY heading error ``theta = psi - psi_road`` (a lane camera), the yaw rate (a gyro),
the longitudinal speed ``vx`` (wheel speeds) and the steering angle it applied; it never reads
``beta`` or the velocity heading error ``dphi``. It knows the map curvature at its position but
plans no speed for the curves ahead.

Lane keeping (Kapania & Gerdes; public reference nkapania/Wolverine ``controllers.py``):

- feedforward: the steady-state steer angle of the curve, ``delta_ff = L kappa + tan(alpha_r)
  - tan(alpha_f)`` with the axle slips that carry ``m a_y`` at the nominal (snow) friction,
  from the inverse of the brush tyre (Kapania's force-to-slip tables). With linear tyres
  (``brush_feedforward=False``) this is the textbook ``kappa (L + K_us vx^2)``, which near the
  friction limit asks for too little steer (0.5 m steady-state error at 25 m/s on S2's curves);
- lookahead feedback ``delta_fb = -k_lk e_la`` with ``e_la = (e - e_ref) + x_la (theta +
  beta_ff)``; ``beta_ff = b kappa + tan(alpha_r)`` is the steady-state sideslip the model
  PREDICTS for the curve from the map (Kapania's ``betaFFW``), not a measurement; without it
  (``sideslip_feedforward=False``) the controller settles off-centre in every curve, since there
  ``theta = -beta``.
Cruise control: ``F = F_drag(vx) - k_speed (vx - V_ref)``, limited to the ISO 15622 ACC envelope
(``+2`` / ``-3.5 m/s^2``), as wheel torque: engine if positive, brakes (static-load split, half
per wheel) if negative.

ESC (paper Sec. VI): ``r_intended = delta vx / (L + K_us vx^2)`` (the paper's ``V cos beta``
is ``vx``, which a production ESC takes from the wheel speeds). When ``|r - r_intended| >
0.1 rad/s`` it cuts the engine torque and brakes one wheel with a torque proportional to the yaw
rate error, saturated at the wheel's brake limit: the outer front wheel on oversteer (the car
yaws more than intended in its direction of rotation, ``r (r - r_intended) > 0``), the inner rear
wheel on understeer. Outer/inner refer to the centre of the turn the car is yawing about:
``r > 0`` (left) -> outer = right. Both corrections brake the wheel on the side the yaw moment
must turn the car toward: the right wheels when ``r - r_intended > 0``.

Steering is limited to ``params.delta_max`` and slewed at ``params.delta_rate_max``; the engine
torque rises at most ``engine_restore_Nm_per_s`` (so it returns gradually after an ESC cut);
every command is a ramp from the previous one over the control period (first-order hold).
The brakes have no ABS: an ESC brake torque above what the tyre transmits locks the wheel.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from drifteval.control import options
from drifteval.control.base import Command, Measurement
# The gains, their options, the info columns and the wheel indices are shared with the device
# step (drifteval.control.esc_jax); importable from here as this controller's own.
from drifteval.control.esc_gains import FL, FR, INFO_KEYS, OPTIONS, RL, RR, ESCGains  # noqa: F401
from drifteval.vehicle import double_track as dt
from drifteval.vehicle.single_track import drag_force
from drifteval.vehicle.params import LC500, VehicleParams


class ESCState(NamedTuple):
    """Everything the controller carries between steps (scenario data plus memory)."""

    knots_s: np.ndarray  # road curvature knots
    knots_kappa: np.ndarray
    v_ref_mps: float
    e_ref_m: float
    period_s: float
    mu_nominal: float  # the snow friction the feedforward assumes (the scenario's base mu)
    u_prev: np.ndarray | None  # (6,) last commanded plant input; None: take the measured one
    intervention_time_s: float
    first_intervention_s_m: float  # nan until the first intervention
    active: bool  # intervening at the last step


class ESCController:
    """LK-CC with an ESC safety filter; follows :class:`drifteval.control.base.Controller`."""

    name = "esc"
    # its summary and info columns (drifteval.control.reports): esc_*, and the lane keeper's
    # and the cruise control's lk_* and cc_* trace columns
    namespace = ("esc", "lk", "cc")

    def __init__(self, params: VehicleParams = LC500, gains: ESCGains | None = None) -> None:
        self.params = params
        self.gains = ESCGains() if gains is None else gains
        p = params
        self._K_us = p.K_us
        self._L = p.L
        # static load split of the cruise brakes, half per wheel
        self._brake_split = np.array([p.b, p.b, p.a, p.a]) / (2.0 * p.L)
        self._brake_max = np.array(
            [p.tau_brake_f_max, p.tau_brake_f_max, p.tau_brake_r_max, p.tau_brake_r_max]
        ) / 2.0  # per wheel

    # -- protocol ------------------------------------------------------------------------------

    def init(self, scenario) -> ESCState:
        road = scenario.road
        return ESCState(
            knots_s=np.asarray(road.knots_s, dtype=float),
            knots_kappa=np.asarray(road.knots_kappa, dtype=float),
            v_ref_mps=float(scenario.v_ref_mps),
            e_ref_m=float(scenario.e_ref_m),
            period_s=float(scenario.control_period_s),
            mu_nominal=float(scenario.friction.base_mu),
            u_prev=None,
            intervention_time_s=0.0,
            first_intervention_s_m=float("nan"),
            active=False,
        )

    def step(self, state: ESCState, meas: Measurement) -> tuple[Command, ESCState, dict]:
        p, g = self.params, self.gains
        xp = meas.x_plant
        s, e, theta = xp[dt.IS], xp[dt.IE], xp[dt.ITHETA]
        vx, r = xp[dt.IVX], xp[dt.IR]
        delta_meas = meas.u_applied[0]
        kappa = float(np.interp(s, state.knots_s, state.knots_kappa))
        u_prev = meas.u_applied if state.u_prev is None else state.u_prev

        # Lane keeping: curvature feedforward + lookahead feedback (no measured sideslip).
        delta_ff, beta_ff = self._feedforward(kappa, vx, state.mu_nominal)
        e_la = (e - state.e_ref_m) + g.x_la_m * (theta + beta_ff)
        delta_fb = -g.k_lk_radpm * e_la
        delta_target = np.clip(delta_ff + delta_fb, -p.delta_max, p.delta_max)
        max_step = p.delta_rate_max * state.period_s
        delta_prev = u_prev[0]
        delta = delta_prev + np.clip(delta_target - delta_prev, -max_step, max_step)

        # Cruise control: P on speed plus drag feedforward, in the ACC envelope.
        drag = drag_force(p, vx, np)
        force = -drag - g.k_speed_Npmps * (vx - state.v_ref_mps)
        force = np.clip(force, p.m * g.a_min_mps2, p.m * g.a_max_mps2 - drag)
        torque = force * p.R_r
        tau_eng = min(max(torque, 0.0), p.tau_eng_max)
        brakes = self._brake_split * min(torque, 0.0)

        # ESC: intended yaw rate from the applied steering (paper Sec. VI).
        r_int = delta_meas * vx / (self._L + self._K_us * vx * vx)
        yaw_err = r - r_int
        threshold = g.yaw_threshold_radps
        if state.active and g.yaw_exit_threshold_radps is not None:
            threshold = g.yaw_exit_threshold_radps
        active = abs(yaw_err) > threshold
        mode, wheel = 0, -1
        if active:
            oversteer = r * yaw_err > 0.0
            mode = 1 if oversteer else -1
            right = yaw_err > 0.0  # a right-side brake turns the car right (negative yaw moment)
            if oversteer:
                wheel = FR if right else FL  # outer front
            else:
                wheel = RR if right else RL  # inner rear
            tau_eng = 0.0
            brakes[wheel] -= g.k_esc_Nm_per_radps * abs(yaw_err)
        brakes = np.maximum(brakes, -self._brake_max)
        tau_eng = min(tau_eng, u_prev[1] + g.engine_restore_Nm_per_s * state.period_s)

        u_end = np.array([delta, tau_eng, *brakes])
        command = Command(u_start=np.array(u_prev, dtype=float), u_end=u_end)
        first_s = state.first_intervention_s_m
        if active and not np.isfinite(first_s):
            first_s = float(s)
        new_state = state._replace(
            u_prev=u_end,
            intervention_time_s=state.intervention_time_s + (state.period_s if active else 0.0),
            first_intervention_s_m=first_s,
            active=bool(active),
        )
        info = {
            "esc_active": float(active),
            "esc_mode": float(mode),
            "esc_wheel": float(wheel),
            "esc_r_intended_radps": float(r_int),
            "esc_yaw_err_radps": float(yaw_err),
            "lk_delta_ff_rad": float(delta_ff),
            "lk_delta_fb_rad": float(delta_fb),
            "lk_lookahead_err_m": float(e_la),
            "cc_force_N": float(force),
        }
        return command, new_state, info

    def device_policy(self, scenario):
        """This controller as a pure JAX step, ``(policy, data)``
        (:mod:`drifteval.control.esc_jax`), so the closed loop can run it on the device; None
        for a subclass that changed the law (it runs through :meth:`step`)."""
        cls = type(self)
        if cls.step is not ESCController.step or cls._feedforward is not ESCController._feedforward:
            return None
        from drifteval.control.esc_jax import ESCPolicy

        return ESCPolicy.of(self.gains), ESCPolicy.data(self.params, self.gains, scenario)

    def _feedforward(self, kappa: float, vx: float, mu: float) -> tuple[float, float]:
        """Steady-state steer angle and sideslip on a curve of curvature ``kappa`` at ``vx``.

        Steady cornering of the single-track model: ``r = vx kappa``, axle forces
        ``Fy_f = m b/L vx^2 kappa``, ``Fy_r = m a/L vx^2 kappa``;
        ``delta = L kappa + tan(alpha_r) - tan(alpha_f)``, ``beta = b kappa + tan(alpha_r)``,
        with ``tan(alpha) = -Fy/C`` (linear) or the brush-tyre inverse at ``mu``.
        """
        p, g = self.params, self.gains
        ay = vx * vx * kappa
        fy_f, fy_r = p.m * p.b / p.L * ay, p.m * p.a / p.L * ay
        if g.brush_feedforward:
            tan_f = -_brush_inverse(fy_f, mu * p.Fz_front_static, p.C_f, g.ff_max_utilisation)
            tan_r = -_brush_inverse(fy_r, mu * p.Fz_rear_static, p.C_r, g.ff_max_utilisation)
        else:
            tan_f, tan_r = -fy_f / p.C_f, -fy_r / p.C_r
        delta_ff = p.L * kappa + tan_r - tan_f
        beta_ff = p.b * kappa + tan_r if g.sideslip_feedforward else 0.0
        return delta_ff, beta_ff

    def summary(self, state: ESCState) -> dict[str, float]:
        return {
            "esc_intervention_time_s": float(state.intervention_time_s),
            "esc_first_intervention_s_m": float(state.first_intervention_s_m),
        }


def _brush_inverse(fy: float, mu_fz: float, C: float, max_utilisation: float) -> float:
    """Signed ``tan(alpha)`` magnitude giving pure lateral force ``|fy|`` on the brush tyre.

    Eq. (2) with ``z = C sigma / (3 mu Fz)`` is ``F = mu Fz (1 - (1 - z)^3)``, so
    ``z = 1 - (1 - F / (mu Fz))^(1/3)``; the utilisation is capped below 1 (the inverse is
    singular at saturation). Returns ``sign(fy) * sigma``.
    """
    u = min(abs(fy) / mu_fz, max_utilisation)
    z = 1.0 - (1.0 - u) ** (1.0 / 3.0)
    return float(np.sign(fy)) * 3.0 * mu_fz * z / C


def make_esc(scenario=None, *, params: VehicleParams | None = None, **gains) -> ESCController:
    """Registry factory: ``make_controller("esc", scenario, k_lk_radpm=..., ...)``.

    ``params``: the car the controller is tuned for (None: ``scenario.vehicle``). ``gains``: any
    :class:`ESCGains` field; an unknown name is a ``ValueError``.
    """
    if params is None:
        params = scenario.vehicle if scenario is not None else LC500
    options.check_all(OPTIONS, gains, where=" of esc")
    return ESCController(params=params, gains=ESCGains(**gains))


make_esc.options = OPTIONS
make_esc.relative_cost = 1.0  # run time relative to other controllers (longest runs start first)
