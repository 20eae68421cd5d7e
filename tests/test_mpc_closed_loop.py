"""The MPC in closed loop: finite, real-time bookkeeping, and the paper's emergent drift."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from drifteval.scenario.friction import IcePatch
from drifteval.scenario.scenarios import make_scenario
from drifteval.sim.closed_loop import run


def test_short_closed_loop_run_stays_finite_and_on_the_lane():
    sc = make_scenario("s2", 25.0, patches=(), distance_m=120.0)
    out = run(sc, "mpc", trace_every=5)
    m = out.metrics
    assert out.status == "ok", out.message
    assert np.all(np.isfinite(out.trace.select_dtypes("number").to_numpy(dtype=float)))
    assert m["max_abs_lat_err_m"] < 0.1
    assert abs(m["min_speed_mps"] - 25.0) < 0.5
    assert m["mpc_fallbacks"] == 0
    assert m["mpc_solve_ms_median"] > 0.0


@pytest.mark.slow
def test_rear_ice_patch_makes_the_mpc_drift_and_beat_esc():
    """Paper V-B: a rear-axle patch at 415 m in the left-hand curve; the MPC answers with a
    drift (|beta| well above 10 deg) and stays near the lane centre, closer than ESC."""
    sc = make_scenario("s2", 25.0, patches=(IcePatch("rear", 415.0, 10.0),), distance_m=540.0)
    mpc = run(sc, "mpc", trace_every=10)
    esc = run(sc, "esc", trace_every=10)
    assert mpc.status == "ok" and esc.status == "ok"
    assert mpc.metrics["max_abs_beta_deg"] > 10.0
    assert not mpc.metrics["departed"]
    assert mpc.metrics["max_abs_lat_err_m"] < 0.7
    assert mpc.metrics["max_abs_lat_err_m"] < 0.75 * esc.metrics["max_abs_lat_err_m"]
    # ESC slows the car more than needed; the MPC keeps its speed
    assert mpc.metrics["min_speed_mps"] > esc.metrics["min_speed_mps"] + 1.0


def test_simulate_cli_reports_mpc_timing_in_json():
    from drifteval.cli import app

    res = CliRunner().invoke(
        app, ["simulate", "--scenario", "s2", "--controller", "mpc", "--speed", "20",
              "--ice", "rear:60:5", "--json"],
        env={"COLUMNS": "200"},
    )
    assert res.exit_code == 0, res.output
    row = json.loads(res.stdout.strip().splitlines()[-1])
    for key in ("mpc_solve_ms_median", "mpc_solve_ms_p99", "mpc_fallbacks"):
        assert key in row
    assert row["controller"] == "mpc" and row["v_ref_mps"] == 20.0
    assert row["status"] == "ok"


def test_an_mpc_that_keeps_failing_ends_the_run_as_solver_failed(monkeypatch):
    """After max_consecutive_fallbacks failed replans in a row the run ends as solver_failed,
    with the reason in its message (not an 'ok' run flying on stale plans)."""
    from drifteval.control.mpc import sqp
    from drifteval.scenario.scenarios import make_scenario
    from drifteval.sim.closed_loop import run

    solve = sqp.SQPSolver.solve

    def failing(self, Z, *args, **kwargs):
        Z_new, info = solve(self, Z, *args, **kwargs)
        if self._qp is not None and kwargs.get("max_iters", 1) == 1:  # after the cold start
            info.status, info.sqp_iters = sqp.STATUS_QP_FAILED, 0
        return Z_new, info

    monkeypatch.setattr(sqp.SQPSolver, "solve", failing)
    out = run(make_scenario("s2", 20.0, patches=(), distance_m=150.0), "mpc",
              max_consecutive_fallbacks=5)
    assert out.status == "solver_failed" and out.metrics["status"] == "solver_failed"
    assert "5 consecutive failed replans" in out.message
    assert out.metrics["sim_time_s"] < 0.5
