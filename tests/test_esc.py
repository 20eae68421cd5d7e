"""The ESC baseline's control laws, one step at a time (no plant): sign conventions, the wheel
the ESC brakes, saturation, the steering limits, mirror symmetry and its blindness to sideslip."""

import numpy as np
import pytest

from drifteval.control.base import Measurement
from drifteval.control.esc import FL, FR, INFO_KEYS, RL, RR, ESCController, make_esc
from drifteval.control.registry import make_controller, resolve
from drifteval.scenario.road import Road
from drifteval.scenario.scenarios import make_scenario
from drifteval.vehicle import double_track as dt
from drifteval.vehicle.params import LC500

P = LC500
R198 = 1.0 / 198.0


def scenario_on(kappa: float, v_ref: float = 25.0):
    road = Road(knots_s=(0.0, 1000.0), knots_kappa=(kappa, kappa))
    return make_scenario("s2", v_ref, patches=(), road=road)


def measure(vx=25.0, vy=0.0, r=0.0, e=-1.85, theta=0.0, delta=0.0, s=100.0, tau_eng=200.0):
    x = np.zeros(dt.NX)
    x[dt.IVX], x[dt.IVY], x[dt.IR] = vx, vy, r
    x[dt.IW] = vx / P.R_f
    x[dt.IS], x[dt.IE], x[dt.ITHETA] = s, e, theta
    u = np.array([delta, tau_eng, 0.0, 0.0, 0.0, 0.0])
    return Measurement(t=0.0, x_st=np.asarray(dt.to_single_track(P, x)), x_plant=x, u_applied=u)


def step(ctrl, sc, meas):
    command, _, info = ctrl.step(ctrl.init(sc), meas)
    return command.u_end, info


def test_registry_builds_esc_and_rejects_unknown_names():
    sc = scenario_on(0.0)
    assert resolve("esc").source == "built-in"
    assert isinstance(make_controller("esc", sc, k_lk_radpm=0.05), ESCController)
    with pytest.raises(ValueError, match="esc"):
        make_controller("pid", sc)
    with pytest.raises(ValueError, match="k_lk"):
        make_esc(sc, k_lk=0.05)
    with pytest.raises(ValueError, match="k_speed_Npmps"):
        make_esc(sc, k_speed_Npmps=-1.0)


def test_lane_keeping_steers_back_to_the_lane_centre():
    ctrl, sc = make_esc(), scenario_on(0.0)
    assert step(ctrl, sc, measure(e=-1.5))[0][0] < 0.0  # left of e_ref: steer right
    assert step(ctrl, sc, measure(e=-2.2))[0][0] > 0.0
    assert step(ctrl, sc, measure(theta=0.02))[0][0] < 0.0  # nose left: steer right
    u, info = step(ctrl, sc, measure())
    assert u[0] == 0.0 and info["esc_active"] == 0.0  # centred on a straight: nothing to do
    assert tuple(info) == INFO_KEYS


def test_feedforward_matches_the_linear_steady_state_at_low_lateral_acceleration():
    ctrl = make_esc()
    vx, kappa = 10.0, 1e-3  # a_y = 0.1 m/s^2: linear range of the brush tyre
    delta_ff, beta_ff = ctrl._feedforward(kappa, vx, 0.4)
    # the tyre-slip parts agree to O(utilisation / 3), here 2.5 % / 3
    assert delta_ff - kappa * P.L == pytest.approx(kappa * P.K_us * vx**2, rel=1e-2)
    assert beta_ff - kappa * P.b == pytest.approx(-kappa * P.m * P.a * vx**2 / (P.L * P.C_r),
                                                  rel=1e-2)
    # Near the friction limit the brush tyre needs more steer than the linear estimate.
    d_brush, _ = ctrl._feedforward(R198, 25.0, 0.4)
    d_linear, _ = make_esc(brush_feedforward=False)._feedforward(R198, 25.0, 0.4)
    assert d_brush > d_linear > 0.0


def test_steering_respects_angle_and_rate_limits():
    ctrl, sc = make_esc(), scenario_on(0.0)
    u, _ = step(ctrl, sc, measure(e=-40.0))  # huge error, wheel straight
    assert u[0] == pytest.approx(P.delta_rate_max * sc.control_period_s)
    u, _ = step(ctrl, sc, measure(e=-40.0, delta=P.delta_max - 0.001))
    assert u[0] == pytest.approx(P.delta_max)


def test_cruise_control_uses_engine_below_and_brakes_above_v_ref():
    ctrl, sc = make_esc(), scenario_on(0.0)
    slow, _ = step(ctrl, sc, measure(vx=22.0))
    assert slow[1] > 0.0 and np.all(slow[2:] == 0.0)
    fast, _ = step(ctrl, sc, measure(vx=30.0))
    assert fast[1] == 0.0 and np.all(fast[2:] < 0.0)
    assert fast[2] / fast[4] == pytest.approx(P.b / P.a)  # static-load brake split
    # ISO 15622 envelope: no more than 3.5 m/s^2 of braking however large the error
    assert -np.sum(fast[2:]) / P.R_r <= 3.5 * P.m + 1e-6


@pytest.mark.parametrize(
    "kappa, r, wheel, mode",
    [
        (R198, 0.30, FR, 1),  # left curve, yawing too much: oversteer, brake outer front
        (R198, 0.02, RL, -1),  # left curve, yawing too little: understeer, brake inner rear
        (-R198, -0.30, FL, 1),  # right curve, oversteer
        (-R198, -0.02, RR, -1),  # right curve, understeer
    ],
)
def test_esc_brakes_the_paper_wheel_and_cuts_the_engine(kappa, r, wheel, mode):
    ctrl, sc = make_esc(), scenario_on(kappa)
    delta = kappa * (P.L + P.K_us * 25.0**2)  # steering for r_intended = V kappa
    u, info = step(ctrl, sc, measure(r=r, delta=delta, tau_eng=500.0))
    assert info["esc_active"] == 1.0 and info["esc_mode"] == mode and info["esc_wheel"] == wheel
    assert u[1] == 0.0  # engine cut
    brakes = u[2:]
    assert brakes[wheel] < 0.0 and np.all(np.delete(brakes, wheel) == 0.0)
    # the braked side turns the car against the yaw rate error
    assert (wheel in (FR, RR)) == (r - info["esc_r_intended_radps"] > 0.0)


def test_esc_threshold_and_brake_torque_growth_with_saturation():
    ctrl, sc = make_esc(), scenario_on(0.0)
    _, info = step(ctrl, sc, measure(r=0.09))
    assert info["esc_active"] == 0.0  # 0.09 rad/s < 0.1 rad/s threshold (paper Sec. VI)
    torques = [step(ctrl, sc, measure(r=r))[0][2 + FL] for r in (-0.12, -0.2, -0.4, -3.0)]
    # r < 0 on a straight: oversteer to the right, the outer front wheel is the left one
    assert torques[0] > torques[1] > torques[2] >= torques[3]
    assert torques[3] == pytest.approx(-P.tau_brake_f_max / 2)
    assert step(ctrl, sc, measure(r=-3.0))[1]["esc_wheel"] == FL


def test_mirror_symmetry():
    ctrl = make_esc()
    left, right = scenario_on(R198), scenario_on(-R198)
    e_ref = left.e_ref_m
    kw = dict(r=0.2, theta=0.01, delta=0.02, vy=0.3)
    u_l, _ = step(ctrl, left, measure(e=e_ref + 0.4, **kw))
    u_r, _ = step(ctrl, right, measure(e=e_ref - 0.4, **{k: -v for k, v in kw.items()}))
    assert u_r[0] == pytest.approx(-u_l[0])
    assert u_r[1] == pytest.approx(u_l[1])
    assert u_r[2:] == pytest.approx(u_l[2:][[1, 0, 3, 2]])  # left and right wheels swap


def test_esc_has_no_sideslip_knowledge():
    # Same body heading, yaw rate, speed and position; very different sideslip (and hence
    # velocity heading error dphi): the command must not change.
    ctrl, sc = make_esc(), scenario_on(R198)
    a, _ = step(ctrl, sc, measure(vy=0.0, r=0.15, delta=0.03))
    b, _ = step(ctrl, sc, measure(vy=-4.0, r=0.15, delta=0.03))
    assert np.array_equal(a, b)


def test_engine_torque_returns_on_a_ramp_after_a_cut():
    ctrl, sc = make_esc(), scenario_on(0.0)
    u, _ = step(ctrl, sc, measure(vx=20.0, tau_eng=0.0))  # 5 m/s slow, engine just cut
    assert u[1] == pytest.approx(ctrl.gains.engine_restore_Nm_per_s * sc.control_period_s)
    u, _ = step(make_esc(engine_restore_Nm_per_s=float("inf")), sc, measure(vx=20.0, tau_eng=0.0))
    assert u[1] > 1000.0  # the paper-literal instant restore


def test_state_accumulates_intervention_time():
    ctrl, sc = make_esc(), scenario_on(0.0)
    state = ctrl.init(sc)
    for k in range(3):
        _, state, _ = ctrl.step(state, measure(r=0.3 if k < 2 else 0.0, s=100.0 + k))
    summary = ctrl.summary(state)
    assert summary["esc_intervention_time_s"] == pytest.approx(2 * sc.control_period_s)
    assert summary["esc_first_intervention_s_m"] == pytest.approx(100.0)
