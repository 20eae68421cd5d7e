"""The oncoming car of S3 and its human driver (paper Sec. V-C).

The other car is the same double-track plant as the ego (:mod:`drifteval.vehicle.double_track`),
on the same road and in the same path coordinates: it drives toward DECREASING ``s`` in the left
lane (``e = +1.85 m``) with its body heading ``theta`` near ``pi``; it reads its friction from its
own map (:meth:`drifteval.scenario.scenarios.OtherVehicle.friction`, the ice in its lane).

Driver model, evaluated every control period:

1. **cruising**: the LK-CC of :mod:`drifteval.control.esc` (Kapania & Gerdes lookahead lane
   keeping with curvature feedforward, cruise control at ``v0_mps``), its ESC filter switched
   off: a human driver, not a stability controller. It runs in the other car's own road frame:
   the road traversed backwards, ``s' = L - s``, ``e' = -e``, ``theta' = theta - pi``,
   ``kappa'(s') = -kappa(L - s')``. That map is a rotation of the path frame by ``pi`` (no mirror),
   so yaw rate, body velocities and the sign of the steer angle are unchanged, and its lane centre
   is ``e' = -lane_e_m``.
2. **on the ice**: the driver keeps lane keeping; on both axles the car slides to ITS left (the
   outside of its right-hand curve), into the ego lane.
3. **panic**, from ``reaction_delay_s`` after the first instant with all four wheels on ice, until
   the end of the run: engine off, every wheel braked at ``brake_level`` of its brake limit (no
   ABS: at 1 the wheels lock on snow), and steering back toward its lane centre,
   ``delta = -steer_gain_radpm (e' - e'_lane)``, with no heading term, at the steering rate limit.
   Steering hard back from the ego lane throws it across the ego's path (paper Sec. V-C).
"""

from __future__ import annotations

from types import SimpleNamespace
from typing import NamedTuple

import numpy as np

from drifteval.control.base import Command, Measurement
from drifteval.control.esc import ESCController, ESCGains, ESCState
from drifteval.scenario.friction import FrictionMap
from drifteval.scenario.road import Road
from drifteval.vehicle import double_track as dt
from drifteval.vehicle import single_track
from drifteval.vehicle.params import VehicleParams

# Yaw-rate threshold that is never reached: the LK-CC without its ESC filter.
_ESC_OFF_RADPS = 1.0e3
INFO_KEYS = ("other_panic", "other_delta_rad", "other_brake_Nm")


def reversed_road(road: Road) -> Road:
    """The same road traversed from its end: ``s' = L - s``, curvature sign flipped."""
    L = road.length_m
    return Road(
        knots_s=tuple(L - s for s in reversed(road.knots_s)),
        knots_kappa=tuple(-k for k in reversed(road.knots_kappa)),
        lane_width_m=road.lane_width_m,
        n_lanes_each_way=road.n_lanes_each_way,
    )


def initial_state(scenario, params: VehicleParams | None = None) -> np.ndarray:
    """Plant state ``(15,)`` of the other car: at ``scenario.other_start_s_m`` in its lane centre,
    heading against the road direction (``theta = pi``) at ``other.v0_mps``, wheels rolling."""
    params = scenario.vehicle if params is None else params
    other, road = scenario.other, scenario.road
    s0 = scenario.other_start_s_m
    x_st = single_track.steady_state(params, other.v0_mps, e=other.lane_e_m, s=s0)
    X0, Y0 = road.frenet_to_xy(s0, other.lane_e_m)
    x = np.array(dt.from_single_track(params, x_st, float(X0), float(Y0), float(road.heading(s0))))
    x[dt.IPSI] += np.pi
    x[dt.ITHETA] += np.pi
    return x


class DriverState(NamedTuple):
    lk: ESCState  # the LK-CC's state, in the car's own road frame
    t_ice_s: float  # first instant with all four wheels on ice; nan before
    panic: bool
    u_prev: np.ndarray | None  # (6,) last command end; None: take the applied input


class HumanDriver:
    """``init() -> DriverState``; ``step(state, t, x, mu, u_applied) -> (Command, state, info)``
    with the other car's plant state ``x: (15,)``, its wheel frictions ``mu: (4,)`` and its
    applied input ``u_applied: (6,)``."""

    def __init__(self, scenario, params: VehicleParams | None = None) -> None:
        params = scenario.vehicle if params is None else params
        if scenario.other is None:
            raise ValueError("scenario has no other vehicle")
        self.other = scenario.other
        self.params = params
        self.base_mu = float(scenario.friction.base_mu)
        self.period_s = float(scenario.control_period_s)
        self.length_m = scenario.road.length_m
        self.lk = ESCController(params, ESCGains(yaw_threshold_radps=_ESC_OFF_RADPS))
        own_view = SimpleNamespace(
            road=reversed_road(scenario.road),
            v_ref_mps=self.other.v0_mps,
            e_ref_m=-self.other.lane_e_m,
            control_period_s=self.period_s,
            friction=FrictionMap(base_mu=self.base_mu),
        )
        self._lk_state0 = self.lk.init(own_view)
        bf, br = 0.5 * params.tau_brake_f_max, 0.5 * params.tau_brake_r_max
        self._panic_brakes = -self.other.brake_level * np.array([bf, bf, br, br])

    def init(self) -> DriverState:
        return DriverState(lk=self._lk_state0, t_ice_s=float("nan"), panic=False, u_prev=None)

    def own_frame(self, x: np.ndarray) -> np.ndarray:
        """The plant state in the car's own road frame (``s' = L - s, e' = -e, theta - pi``)."""
        x = np.array(x, dtype=float, copy=True)
        x[dt.IS] = self.length_m - x[dt.IS]
        x[dt.IE] = -x[dt.IE]
        x[dt.ITHETA] = np.angle(np.exp(1j * (x[dt.ITHETA] - np.pi)))
        return x

    def step(self, state: DriverState, t: float, x, mu, u_applied):
        p, other = self.params, self.other
        u_prev = np.asarray(u_applied if state.u_prev is None else state.u_prev, dtype=float)
        t_ice = state.t_ice_s
        if not np.isfinite(t_ice) and np.all(np.asarray(mu) < self.base_mu - 1e-9):
            t_ice = float(t)
        panic = state.panic or (np.isfinite(t_ice) and t >= t_ice + other.reaction_delay_s - 1e-9)
        x_own = self.own_frame(x)
        # the LK-CC keeps running (its memory stays current) but is overridden in the panic
        meas = Measurement(t=t, x_st=np.full(single_track.NX, np.nan), x_plant=x_own,
                           u_applied=np.asarray(u_applied, dtype=float))
        cmd, lk_state, _ = self.lk.step(state.lk, meas)
        u_end = np.array(cmd.u_end, dtype=float)
        if panic:
            target = -other.steer_gain_radpm * (x_own[dt.IE] - (-other.lane_e_m))
            target = float(np.clip(target, -p.delta_max, p.delta_max))
            step = p.delta_rate_max * self.period_s
            u_end[0] = u_prev[0] + np.clip(target - u_prev[0], -step, step)
            u_end[1] = 0.0
            u_end[2:] = self._panic_brakes
        lk_state = lk_state._replace(u_prev=u_end)
        new = DriverState(lk=lk_state, t_ice_s=t_ice, panic=bool(panic), u_prev=u_end)
        info = {
            "other_panic": float(panic),
            "other_delta_rad": float(u_end[0]),
            "other_brake_Nm": float(np.sum(u_end[2:])),
        }
        return Command(u_start=u_prev, u_end=u_end), new, info
