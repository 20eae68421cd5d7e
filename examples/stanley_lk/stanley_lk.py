"""A lane keeper of one's own, as a drifteval controller plugin (one file, no drifteval edits).

Steering is the Stanley law (Hoffmann et al. 2007, the Stanford DARPA Grand Challenge car),
written for the road frame of drifteval (``e`` positive to the left, ``theta`` the body heading
relative to the road):

    delta = kappa (L + K_us vx^2) - k_heading theta - atan(k_stanley (e_front - e_ref) / (v_soft + vx))

with ``e_front = e + a sin(theta)`` the lateral offset of the front axle and ``kappa (L + K_us
vx^2)`` the steady-state steer of the curve with linear tyres (``K_us``: the understeer gradient). Speed is a proportional law on the wheel torque toward
``V_ref`` with a drag feed-forward; positive torque goes to the engine, negative to the brakes
split by the static axle loads. It knows the map curvature and nothing about friction, so on ice
it is what it is: a plain lane keeper, to compare with drifteval's ``mpc`` and ``esc``.

The drifteval controller protocol (``drifteval/control/base.py``): a factory
``make_controller(scenario, **options)`` returning an object with ``init``, ``step`` and
``summary``. Declared options are checked by drifteval before any run starts. What it
reports lands in the columns of its ``namespace`` (``stanley_*``).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from drifteval.control.base import Command, Measurement
from drifteval.control.options import Option
from drifteval.vehicle import double_track as dt


class StanleyState(NamedTuple):
    knots_s: np.ndarray
    knots_kappa: np.ndarray
    v_ref: float
    e_ref: float
    u_prev: np.ndarray | None
    max_abs_delta: float


class StanleyLaneKeeper:
    name = "stanley"
    namespace = "stanley"  # its row and trace columns: stanley_* (else ctl_*)

    def __init__(self, scenario, k_stanley=3.0, k_heading=1.0, v_soft_mps=1.0,
                 k_speed_Npmps=3000.0):
        self.car = scenario.vehicle
        self.k_stanley, self.k_heading = k_stanley, k_heading
        self.v_soft, self.k_speed = v_soft_mps, k_speed_Npmps

    def init(self, scenario) -> StanleyState:
        road = scenario.road
        return StanleyState(np.asarray(road.knots_s, float), np.asarray(road.knots_kappa, float),
                            float(scenario.v_ref_mps), float(scenario.e_ref_m), None, 0.0)

    def step(self, state: StanleyState, meas: Measurement):
        p, x = self.car, meas.x_plant
        s, e, theta, vx = x[dt.IS], x[dt.IE], x[dt.ITHETA], x[dt.IVX]
        kappa = float(np.interp(s, state.knots_s, state.knots_kappa))
        e_front = e + p.a * math.sin(theta)
        delta = (kappa * (p.L + p.K_us * vx * vx) - self.k_heading * theta
                 - math.atan(self.k_stanley * (e_front - state.e_ref) / (self.v_soft + max(vx, 0.0))))
        delta = float(np.clip(delta, -p.delta_max, p.delta_max))
        drag = p.drag_quad * vx * vx + p.drag_roll
        force = drag - self.k_speed * (vx - state.v_ref)
        torque = force * p.R_r
        u = np.zeros(6)
        u[0] = delta
        if torque >= 0.0:
            u[1] = min(torque, p.tau_eng_max)
        else:
            share_f = p.b / p.L
            u[2:4] = 0.5 * share_f * torque
            u[4:6] = 0.5 * (1.0 - share_f) * torque
        u_start = meas.u_applied if state.u_prev is None else state.u_prev
        state = state._replace(u_prev=u, max_abs_delta=max(state.max_abs_delta, abs(delta)))
        info = {"stanley_kappa_1pm": kappa, "stanley_front_err_m": e_front - state.e_ref}
        return Command(u_start=np.asarray(u_start, float), u_end=u), state, info

    def summary(self, state: StanleyState) -> dict[str, float]:
        return {"stanley_max_abs_delta_rad": float(state.max_abs_delta)}


def make_controller(scenario, **options) -> StanleyLaneKeeper:
    """Stanley lane keeping with proportional speed control (examples/stanley_lk)."""
    return StanleyLaneKeeper(scenario, **options)


make_controller.options = (
    Option("k_stanley", "float", 3.0, low=0.0, doc="cross-track gain, 1/s"),
    Option("k_heading", "float", 1.0, low=0.0, doc="heading-error gain"),
    Option("v_soft_mps", "float", 1.0, low=0.0, low_open=True, doc="softening speed, m/s"),
    Option("k_speed_Npmps", "float", 3000.0, low=0.0, doc="speed gain, N/(m/s)"),
)
