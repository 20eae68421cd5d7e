"""Stability-controllability analysis (paper Sec. VI-A) and campaign statistics: the physics a
vehicle engineer would check on the linearised single-track model, and the statistical
properties of the confidence intervals and paired tests."""

import numpy as np
import pandas as pd
import pytest

from drifteval.analysis import stability, stats
from drifteval.scenario.scenarios import make_scenario
from drifteval.vehicle import single_track as st
from drifteval.vehicle.params import LC500


def trace_of(states, inputs, mu_front, mu_rear, dt=0.02):
    """A minimal trace (the columns closed_loop.run writes) holding single-track states ``(N, 9)``
    and inputs ``(N, 4)``; axle values split evenly over the two wheels."""
    X, U = np.atleast_2d(states), np.atleast_2d(inputs)
    n = X.shape[0]
    mu_f, mu_r = np.broadcast_to(mu_front, n), np.broadcast_to(mu_rear, n)
    return pd.DataFrame({
        "t_s": dt * np.arange(n), "s_m": X[:, st.IS], "e_m": X[:, st.IE],
        "beta_rad": X[:, st.IBETA], "V_mps": X[:, st.IV], "dphi_rad": X[:, st.IDPHI],
        "r_radps": X[:, st.IR], "dFz_x_N": X[:, st.IDFZ],
        "omega_fl_radps": X[:, st.IWF], "omega_fr_radps": X[:, st.IWF],
        "omega_rl_radps": X[:, st.IWR], "omega_rr_radps": X[:, st.IWR],
        "delta_rad": U[:, 0], "tau_eng_Nm": U[:, 1],
        "tau_brake_fl_Nm": 0.5 * U[:, 2], "tau_brake_fr_Nm": 0.5 * U[:, 2],
        "tau_brake_rl_Nm": 0.5 * U[:, 3], "tau_brake_rr_Nm": 0.5 * U[:, 3],
        "mu_fl": mu_f, "mu_fr": mu_f, "mu_rl": mu_r, "mu_rr": mu_r,
    })


SCENARIO = make_scenario("s2", 20.0, patches=())  # the first 50 m of the road are straight
STRAIGHT = np.asarray(st.steady_state(LC500, 20.0, s=10.0))


def drift_state(r=0.3, beta=-0.3):
    return STRAIGHT + np.eye(9)[st.IR] * r + np.eye(9)[st.IBETA] * beta


def one_row(x, u, mu_f, mu_r):
    return stability.stability_table(trace_of(x, u, mu_f, mu_r), SCENARIO).iloc[0]


def test_straight_line_with_grip_is_stable_with_the_linear_steering_gain():
    row = one_row(STRAIGHT, [0.0, 0.0, 0.0, 0.0], 0.4, 0.4)
    assert row["max_real_eig_1ps"] < 0.0 and row["max_real_eig_yaw_slip_1ps"] < -1.0
    assert not row["unstable"]
    # rolling straight, d rdot/d delta = a C_f / I_z (front cornering stiffness at the front lever)
    assert row["drdot_ddelta_1ps2"] == pytest.approx(LC500.a * LC500.C_f / LC500.I_z, rel=0.01)
    assert row["dbetadot_ddelta_1ps"] > 0.0


def test_countersteered_drift_with_the_rear_saturated_is_unstable_and_steerable():
    # beta -0.3 rad, r 0.3 rad/s, countersteer so the front tyres stay in their linear range
    row = one_row(drift_state(), [-0.27, 1500.0, 0.0, 0.0], 0.4, 0.1)
    assert row["max_real_eig_1ps"] > 1.0 and row["unstable"]
    assert row["drdot_ddelta_1ps2"] > 10.0  # the front axle keeps its authority


def test_steering_authority_vanishes_with_the_front_axle_saturated():
    grip = one_row(STRAIGHT, [0.0, 0.0, 0.0, 0.0], 0.4, 0.4)["drdot_ddelta_1ps2"]
    # 0.3 rad of steer on front ice: slip angle far beyond 3 mu Fz / C_f
    sat = one_row(STRAIGHT, [0.3, 0.0, 0.0, 0.0], 0.1, 0.4)
    assert abs(sat["drdot_ddelta_1ps2"]) < 0.01 * grip
    assert abs(sat["dbetadot_ddelta_1ps"]) < 0.01 * grip


def test_the_friction_under_the_rear_axle_decides_stability_in_a_curve():
    corner = STRAIGHT + np.eye(9)[st.IR] * 0.1 + np.eye(9)[st.IBETA] * -0.02
    u = [0.03, 300.0, 0.0, 0.0]
    assert not one_row(corner, u, 0.4, 0.4)["unstable"]
    assert one_row(corner, u, 0.4, 0.1)["unstable"]  # same state, rear on ice


def test_path_states_are_excluded_from_the_stability_measure():
    row = one_row(STRAIGHT, [0.0, 0.0, 0.0, 0.0], 0.4, 0.4)
    # the s integrator keeps the full A at (numerically) zero
    assert row["max_real_eig_full_1ps"] == pytest.approx(0.0, abs=1e-9)
    assert row["max_real_eig_1ps"] < row["max_real_eig_full_1ps"]


def test_missing_columns_are_named():
    trace = trace_of(STRAIGHT, [0.0] * 4, 0.4, 0.4).drop(columns=["mu_rl"])
    with pytest.raises(ValueError, match="mu_rl"):
        stability.stability_table(trace, SCENARIO)


def test_spans_durations_and_distances():
    t = 0.02 * np.arange(10)
    s = 20.0 * t
    mask = np.array([0, 1, 1, 1, 0, 0, 1, 0, 0, 1], bool)
    spans = stability.spans(t, s, mask)
    assert [(round(x.duration_s, 6), round(x.distance_m, 6)) for x in spans] == [
        (0.06, 1.2), (0.02, 0.4), (0.0, 0.0)]


def test_authority_spans_say_who_steers_better_where():
    s = np.linspace(400.0, 520.0, 241)
    a = pd.DataFrame({"s_m": s, "drdot_ddelta_1ps2": np.where(s < 460, 20.0, 5.0)})
    b = pd.DataFrame({"s_m": s, "drdot_ddelta_1ps2": np.where(s < 460, 5.0, 20.5)})
    out = stability.authority_spans({"MPC": a, "ESC": b}, (415.0, 520.0))
    assert [x[0] for x in out] == ["MPC", "ESC"]
    assert out[0][1] == 415.0 and out[1][2] == 520.0 and abs(out[0][2] - 460.0) <= 0.5
    same = stability.authority_spans({"MPC": a, "ESC": a}, (415.0, 520.0))
    assert same == [(stability.SIMILAR, 415.0, 520.0)]


def test_default_window_follows_the_rear_patch():
    assert stability.default_window(make_scenario("s2", 25.0), 0, 800) == (415.0, 520.0)
    assert stability.default_window(SCENARIO, 3.0, 700.0) == (3.0, 700.0)


# -- statistics --------------------------------------------------------------------------------


def test_bootstrap_ci_contains_the_median_and_narrows_with_n():
    rng = np.random.default_rng(7)
    widths = []
    for n in (20, 500):
        x = rng.lognormal(mean=-1.0, sigma=0.8, size=n)
        med, lo, hi = stats.median_ci(x)
        assert med == pytest.approx(np.median(x)) and lo <= med <= hi
        widths.append(hi - lo)
    assert widths[1] < 0.5 * widths[0]
    assert stats.median_ci([0.3]) == (0.3, 0.3, 0.3)
    assert all(np.isnan(stats.median_ci([])))


def test_bootstrap_is_reproducible():
    x = np.random.default_rng(1).normal(size=50)
    assert stats.median_ci(x) == stats.median_ci(x)


def test_wilcoxon_detects_a_shift_and_not_an_identical_sample():
    rng = np.random.default_rng(3)
    esc = rng.lognormal(-1.0, 0.5, size=30)
    mpc = esc * 0.6 + rng.normal(0.0, 0.01, size=30)
    shifted = stats.wilcoxon_paired(mpc, esc)
    assert shifted["p_value"] < 1e-4 and shifted["median_diff"] < 0.0
    assert shifted["n_a_lower"] == 30 and shifted["note"] == ""
    same = stats.wilcoxon_paired(esc, esc)
    assert np.isnan(same["p_value"]) and same["note"].startswith("n too small")
    noise = stats.wilcoxon_paired(esc + rng.normal(0.0, 0.05, size=30), esc)
    assert noise["p_value"] > 0.05


def test_wilcoxon_needs_six_nonzero_pairs_and_handles_ties():
    small = stats.wilcoxon_paired([1, 2, 3, 4, 5], [0, 1, 2, 3, 4])
    assert small["n_pairs"] == 5 and small["note"].startswith("n too small")
    # 4 zero differences and 8 tied non-zero ones: tested on the 8
    a = np.array([1.0] * 4 + [2.0] * 8)
    b = np.array([1.0] * 4 + [1.5] * 8)
    res = stats.wilcoxon_paired(a, b)
    assert res["n_nonzero"] == 8 and res["p_value"] < 0.05 and res["median_diff"] == 0.5


def test_paired_tests_pair_by_ice_set_not_by_row_order():
    rng = np.random.default_rng(5)
    sets = np.arange(12)
    esc = pd.DataFrame({"controller": "esc", "ice_set": sets, "v_ref_mps": 25.0, "status": "ok",
                        "mean_abs_lat_err_m": rng.uniform(0.1, 0.4, 12),
                        "max_abs_lat_err_m": rng.uniform(0.5, 2.0, 12)})
    mpc = esc.assign(controller="mpc", mean_abs_lat_err_m=esc.mean_abs_lat_err_m - 0.05,
                     max_abs_lat_err_m=esc.max_abs_lat_err_m - 0.2)
    # an ended run (counted) of a unit the baseline never drove makes no pair; a lost baseline
    # run is counted in n_lost_pairs
    failed = mpc.iloc[[0]].assign(ice_set=99, status="diverged")
    lost = esc.iloc[[0]].assign(ice_set=98, status="timeout", mean_abs_lat_err_m=np.nan,
                                max_abs_lat_err_m=np.nan)
    runs = pd.concat([esc, mpc, failed, lost]).sample(frac=1.0, random_state=1)
    out = stats.paired_tests(runs).set_index("metric")
    assert out.loc["max_abs_lat_err_m", "median_diff"] == pytest.approx(-0.2)
    assert out.loc["mean_abs_lat_err_m", "n_pairs"] == 12
    assert (out["n_arm_ended"] == 0).all() and (out["n_lost_pairs"] == 1).all()
    assert out.loc["max_abs_lat_err_m", "n_arm_lower"] == 12
    assert (out["p_value"] < 0.01).all()


def test_median_ci_table_uses_ok_and_ended_runs_and_leaves_out_lost_ones():
    # the error run has metrics (the controller ended it): counted; the timeout and the error
    # without metrics (raised before the run started) are lost, even with a value elsewhere
    runs = pd.DataFrame({"controller": ["mpc"] * 6, "v_ref_mps": 20.0, "ice_set": range(6),
                         "status": ["ok", "ok", "ok", "error", "timeout", "error"],
                         "mean_abs_lat_err_m": [0.1, 0.2, 0.3, 99.0, np.nan, -5.0],
                         "max_abs_lat_err_m": [1.0, 2.0, 3.0, 99.0, np.nan, np.nan],
                         "max_abs_beta_deg": [1.0, 2.0, 3.0, 99.0, 0.0, -5.0]})
    table = stats.median_ci_table(runs).set_index("metric")
    assert table.loc["max_abs_lat_err_m", "median"] == 2.5
    assert table.loc["mean_abs_lat_err_m", "median"] == 0.25
    assert table.loc["max_abs_lat_err_m", "ci_high"] > 3.0  # above every ok value
    assert (table["n"] == 4).all() and (table["n_ended"] == 1).all()
    assert stats.outcome(runs).tolist() == ["ok", "ok", "ok", "ended", "lost", "lost"]


@pytest.mark.slow
def test_s2_rear_patch_mpc_stays_unstable_while_esc_returns_to_stability():
    """Paper Sec. VI-A: during the drift after the rear patch the MPC keeps the open-loop car
    locally unstable in one stretch, ESC drives it back to stability in between."""
    from drifteval.sim.closed_loop import run

    scenario = make_scenario("s2", 25.0)
    summary = {}
    for name in ("mpc", "esc"):
        outcome = run(scenario, name, trace_every=1)
        assert outcome.status == "ok"
        summary[name] = stability.unstable_spans(
            stability.stability_table(outcome.trace, scenario), stability.S2_REAR_WINDOW_M)
    assert len(summary["mpc"]) == 1 and summary["mpc"][0].duration_s > 1.0
    assert len(summary["esc"]) >= 2
