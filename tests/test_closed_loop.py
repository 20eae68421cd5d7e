"""Closed loop: run ends, statuses that never raise, metrics, the trace, and the paper's
qualitative ESC results on S2 (Sec. VI)."""

import dataclasses

import numpy as np
import pandas as pd
import pytest

from drifteval.control.base import Command
from drifteval.control.esc import FR
from drifteval.scenario.scenarios import make_scenario
from drifteval.sim import metrics
from drifteval.sim.closed_loop import (
    INPUT_COLUMNS,
    MU_COLUMNS,
    initial_state,
    read_trace,
    run,
    write_trace,
)
from drifteval.vehicle import double_track as dt
from drifteval.vehicle.params import LC500


class Constant:
    """Holds one plant input; optionally fails at a given step."""

    name = "constant"

    def __init__(self, u, fail_at=None, exc=None):
        self.u, self.fail_at, self.exc = np.asarray(u, dtype=float), fail_at, exc

    def init(self, scenario):
        return 0

    def step(self, k, meas):
        if self.fail_at is not None and k >= self.fail_at:
            if self.exc is not None:
                raise self.exc
            return Command(np.full(6, np.nan), np.full(6, np.nan)), k + 1, {}
        return Command(self.u, self.u), k + 1, {"k": float(k)}

    def summary(self, k):
        return {"steps": float(k)}


class SolverFailed(RuntimeError):
    status = "solver_failed"


CRUISE = [0.0, 220.0, 0.0, 0.0, 0.0, 0.0]


@pytest.fixture(scope="module")
def esc_15_no_ice():
    return run(make_scenario("s2", 15.0, patches=()), "esc")


@pytest.fixture(scope="module")
def esc_25_paper():
    return run(make_scenario("s2", 25.0), "esc")


# -- the paper's ESC results ----------------------------------------------------------------------


@pytest.mark.slow
def test_esc_keeps_the_lane_at_15_mps_without_ice(esc_15_no_ice):
    m = esc_15_no_ice.metrics
    assert esc_15_no_ice.status == "ok" and not m["aborted"] and not m["departed"]
    assert m["max_abs_lat_err_m"] < 0.3
    assert m["distance_m"] == pytest.approx(800.0, abs=0.5)
    assert m["esc_intervention_time_s"] == 0.0
    assert m["min_speed_mps"] > 14.5


@pytest.mark.slow
def test_esc_on_the_paper_ice_patches_at_25_mps(esc_25_paper, esc_15_no_ice):
    out = esc_25_paper
    m, tr = out.metrics, out.trace
    assert out.status == "ok" and not m["aborted"]
    assert m["esc_intervention_time_s"] > 0.0
    # The rear patch (415 m, in a left-hand curve) makes the car oversteer; the ESC brakes the
    # outer (right) front wheel and cuts the engine (paper Sec. VI-A).
    # (A trace row holds the input applied at its instant; its ESC info is the decision taken
    # then, which the plant receives over the next period: look one row ahead.)
    ahead = tr.shift(-1)
    after_rear = (tr.s_m > 415.0) & (tr.s_m < 430.0) & (tr.esc_active == 1.0)
    first = tr[after_rear].index[0]
    assert tr.esc_mode[first] == 1.0 and tr.esc_wheel[first] == FR and tr.r_radps[first] > 0.0
    assert ahead.tau_brake_fr_Nm[first] < 0.0 and ahead.tau_eng_Nm[first] == 0.0
    # Large lateral excursion compared with the same controller at 15 m/s, and the ESC slows
    # the car (cruise control alone would hold V_ref within a few tenths of a m/s).
    assert m["max_abs_lat_err_m"] > 0.8
    assert m["max_abs_lat_err_m"] > 10.0 * esc_15_no_ice.metrics["max_abs_lat_err_m"]
    assert m["min_speed_mps"] < 24.0
    assert m["max_abs_beta_deg"] > 3.0
    after = tr[(tr.s_m > 415.0) & (tr.s_m < 520.0)]
    assert after.V_mps.min() < 24.0 and after.lat_err_m.abs().max() > 0.5


# -- run ends and statuses ------------------------------------------------------------------------


def test_run_aborts_beyond_20_m():
    out = run(make_scenario("s2", 25.0), Constant([0.2, *CRUISE[1:]]))
    m = out.metrics
    assert out.status == "ok" and m["aborted"] and m["departed"]
    assert "aborted" in out.message
    assert m["distance_m"] < 800.0
    last_e = out.trace.e_m.iloc[-1]
    assert 20.0 < abs(last_e) < 20.1  # stopped at the first plant step beyond 20 m
    assert m["max_off_road_m"] > 15.0
    assert m["ctl_steps"] == pytest.approx(m["sim_time_s"] / 0.02, abs=1.0)  # summary() in metrics, in the default namespace


class NotACommand(Constant):
    """Returns a bare tuple instead of a Command from ``fail_at`` on, with its info."""

    def step(self, k, meas):
        if k >= self.fail_at:
            return (self.u, self.u), k + 1, {"k": float(k)}
        return super().step(k, meas)


def test_a_step_that_returns_no_command_ends_the_run_with_its_info_in_the_last_row():
    out = run(make_scenario("s2", 25.0), NotACommand(CRUISE, fail_at=10), trace_every=1)
    assert out.status == "error" and "AttributeError" in out.message
    assert out.message.startswith("controller step failed at t = 0.20 s")
    assert out.metrics["ctl_steps"] == 11  # the failed step's state is the controller's last
    assert out.trace.t_s.iloc[-1] == pytest.approx(0.2)
    assert out.trace.ctl_k.iloc[-1] == 10.0  # the info the failed step returned


def test_non_finite_command_is_an_error_not_an_exception():
    out = run(make_scenario("s2", 25.0), Constant(CRUISE, fail_at=10))
    assert out.status == "error" and "non-finite" in out.message
    assert out.metrics["status"] == "error"
    assert out.metrics["sim_time_s"] == pytest.approx(10 * 0.02)
    assert np.isfinite(out.metrics["max_abs_lat_err_m"])


def test_exception_in_a_step_is_an_error_with_its_message():
    out = run(make_scenario("s2", 25.0), Constant(CRUISE, fail_at=3, exc=ZeroDivisionError("boom")))
    assert out.status == "error" and "ZeroDivisionError: boom" in out.message
    out = run(make_scenario("s2", 25.0), Constant(CRUISE, fail_at=3, exc=SolverFailed("QP")))
    assert out.status == "solver_failed" and "QP" in out.message


def test_plant_blow_up_is_diverged():
    # Negative drag: an ever-accelerating car, past any physical speed within a few seconds.
    # Scenario refuses such a car, so it is planted past the validation: the guard under test
    # is the closed loop's, for a blow-up that valid parameters could still produce.
    scenario = make_scenario("s2", 25.0, patches=())
    object.__setattr__(scenario, "vehicle", dataclasses.replace(LC500, drag_quad=-20.0))
    out = run(scenario, Constant(CRUISE))
    assert out.status == "diverged" and "diverged" in out.message
    assert out.metrics["status"] == "diverged"
    assert np.all(np.isfinite(out.trace[["s_m", "e_m", "V_mps"]].to_numpy()))


def test_time_limit_ends_a_stopped_car():
    brake = [0.0, 0.0, -1000.0, -1000.0, -800.0, -800.0]
    out = run(make_scenario("s2", 10.0, patches=(), max_time_s=6.0), Constant(brake))
    assert out.status == "ok" and "time limit" in out.message
    assert out.metrics["sim_time_s"] == pytest.approx(6.0)
    assert out.metrics["min_speed_mps"] < 0.5


# -- trace ----------------------------------------------------------------------------------------


def test_trace_columns_rate_and_file_round_trip(esc_25_paper, tmp_path):
    tr = esc_25_paper.trace
    for col in ("t_s", "s_m", "e_m", "X_m", "Y_m", "psi_rad", "r_radps", "beta_rad", "V_mps",
                "omega_fl_radps", "omega_rr_radps", *INPUT_COLUMNS, *MU_COLUMNS, "esc_active"):
        assert col in tr, col
    assert np.median(np.diff(tr.t_s)) == pytest.approx(0.1)  # every 5th 20 ms step
    assert tr.s_m.iloc[-1] >= 800.0
    # the trace sees the ice under the right wheels
    on_rear = tr[(tr.s_m > 415.0 + LC500.b + 0.5) & (tr.s_m < 425.0 + LC500.b - 0.5)]
    assert (on_rear.mu_rl == 0.1).all() and (on_rear.mu_fl == 0.4).all()
    # metrics come from every plant step, so they bound the down-sampled trace
    m = esc_25_paper.metrics
    assert m["max_abs_lat_err_m"] >= np.max(np.abs(tr.lat_err_m)) - 1e-12
    assert m["max_abs_beta_deg"] >= np.degrees(np.max(np.abs(tr.beta_rad))) - 1e-9

    sc = make_scenario("s2", 25.0)
    path = write_trace(tmp_path / "run.parquet", tr, sc, metrics=m, controller="esc")
    back, sc_back = read_trace(path)
    assert sc_back == sc and sc_back.patches == sc.patches
    pd.testing.assert_frame_equal(back, tr)
    assert back.attrs["controller"] == "esc"
    assert back.attrs["metrics"]["max_abs_lat_err_m"] == pytest.approx(m["max_abs_lat_err_m"])


def test_initial_state_is_centred_in_the_right_lane_at_v_ref():
    sc = make_scenario("s2", 25.0, s0_m=100.0)
    x = initial_state(sc)
    assert x[dt.IS] == 100.0 and x[dt.IE] == -1.85 and x[dt.ITHETA] == 0.0
    assert x[dt.IVX] == 25.0 and x[dt.IVY] == 0.0
    assert np.allclose(x[dt.IW], 25.0 / LC500.R_f)
    X, Y = sc.road.frenet_to_xy(100.0, -1.85)
    assert (x[dt.IX], x[dt.IY]) == pytest.approx((float(X), float(Y)))


# -- metrics on a hand-made history ---------------------------------------------------------------


def hand_made(e, vx, vy, theta=None, s=None):
    n = len(e)
    X = np.zeros((n, dt.NX))
    X[:, dt.IE], X[:, dt.IVX], X[:, dt.IVY] = e, vx, vy
    X[:, dt.ITHETA] = 0.0 if theta is None else theta
    X[:, dt.IS] = np.arange(n) * 10.0 if s is None else s
    return X


def state_metrics(t, X):
    return metrics.state_metrics(t, X, e_ref_m=-1.85, lane_half_width_m=1.85,
                                 abort_lat_err_m=20.0, left_edge_m=3.7, right_edge_m=-3.7,
                                 params=LC500)


def test_metrics_exact_on_a_hand_made_history():
    t = np.array([0.0, 1.0, 2.0, 4.0])
    e = np.array([-1.85, -0.85, -0.85, -3.85])  # |e - e_ref| = 0, 1, 1, 2
    X = hand_made(e, vx=[10.0, 10.0, 5.0, 10.0], vy=[0.0, 10.0, 0.0, 0.0])
    m = state_metrics(t, X)
    # trapezoid: (0.5 + 1 + 2 * 1.5) / 4
    assert m["mean_abs_lat_err_m"] == pytest.approx(4.5 / 4.0)
    assert m["max_abs_lat_err_m"] == pytest.approx(2.0)
    assert m["max_abs_beta_deg"] == pytest.approx(45.0)
    assert m["departed"] is True and m["aborted"] is False
    assert m["min_speed_mps"] == pytest.approx(5.0)
    assert m["distance_m"] == pytest.approx(30.0)
    assert m["sim_time_s"] == pytest.approx(4.0)
    # CoM at -3.85 with theta = 0: the right-hand corners are half a body width further out
    assert m["max_off_road_m"] == pytest.approx(0.15 + LC500.body_width_m / 2)
    assert set(m) | {"wall_time_s", "status"} == set(metrics.METRIC_COLUMNS)


def test_off_road_uses_the_body_corners():
    half_w, half_l = LC500.body_width_m / 2, LC500.body_length_m / 2
    inside = hand_made([3.7 - half_w - 0.01], vx=[10.0], vy=[0.0])
    assert state_metrics(np.zeros(1), inside)["max_off_road_m"] == 0.0
    th = 0.3  # yawed left: the front-left corner sticks out most
    yawed = hand_made([3.7 - half_w - 0.01], vx=[10.0], vy=[0.0], theta=[th])
    expected = 3.7 - half_w - 0.01 + half_l * np.sin(th) + half_w * np.cos(th) - 3.7
    assert state_metrics(np.zeros(1), yawed)["max_off_road_m"] == pytest.approx(expected)
    assert state_metrics(np.zeros(1), hand_made([-25.0], [1.0], [0.0]))["aborted"] is True
