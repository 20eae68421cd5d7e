"""``bench qp``: recording the MPC's QPs leaves the run's bits alone and sees every QP; a replay
with the run's settings is OSQP's run again, bit for bit; the reference is feasible and no
costlier than OSQP's solutions (by the optimality bound); a recording round-trips through its
file exactly; the command's errors are one line and its JSON has the documented keys."""

import json

import numpy as np
import osqp
import pytest
from typer.testing import CliRunner

from drifteval.bench import qp
from drifteval.cli import app
from tests.helpers import one_error_line, run_cli

# S2 at 25 m/s to 180 m: past the first ice patch (front axle, 147-157 m), about 375 QPs
SPEED_MPS, DISTANCE_M = 25.0, 180.0
CLOCK_METRICS = ("wall_time_s", "mpc_solve_ms_median", "mpc_solve_ms_p99", "mpc_solve_ms_max")
runner = CliRunner()


@pytest.fixture(scope="module")
def rec():
    return qp.record_qps("s2", SPEED_MPS, DISTANCE_M)


def bits(metrics: dict) -> dict:
    """The metrics that follow from the run (not the clock), floats by their bits."""
    return {k: float(v).hex() if isinstance(v, float) else v for k, v in metrics.items()
            if k not in CLOCK_METRICS}


def test_recording_changes_nothing_and_sees_every_qp(rec):
    from drifteval.control.mpc import sqp
    from drifteval.control.mpc.controller import replan_log
    from drifteval.sim.closed_loop import run

    assert sqp.osqp is osqp  # the shim is gone
    sc, ctl = qp.build_run("s2", SPEED_MPS, DISTANCE_M)
    out = run(sc, ctl, trace_every=qp.TRACE_EVERY)
    assert out.status == rec.meta["run_status"] == "ok"
    assert set(CLOCK_METRICS) <= set(out.metrics)
    assert bits(rec.meta["metrics"]) == bits(out.metrics)
    # every QP: the cold first replan's (cap x10), then one per warm replan as the log counts
    log = replan_log(out.final_state)
    cold = rec.max_iter == 10 * ctl.mp.osqp_max_iter
    assert out.final_state.fallbacks == 0 and 1 <= cold.sum() <= ctl.mp.sqp_iters_cold
    assert np.all(cold[: cold.sum()])
    assert (~cold).sum() == sum(log["sqp_iters"]) and rec.iters[~cold].sum() == sum(
        log["osqp_iters"])
    assert rec.n_qps > 300 and np.all(rec.solver == 0)


def test_the_shim_is_removed_on_error():
    from drifteval.control.mpc import sqp

    with pytest.raises(KeyError):
        with qp._recording():
            assert sqp.osqp is not osqp
            raise KeyError("inside")
    assert sqp.osqp is osqp


def test_replay_with_the_runs_settings_is_the_run_bit_for_bit(rec):
    r = qp.replay_osqp(rec, reps=2)
    assert np.array_equal(r["x"], rec.x) and np.array_equal(r["y"], rec.y)
    assert np.array_equal(r["iters"], rec.iters) and list(r["status"]) == list(rec.status)
    assert r["same_every_pass"] and r["times_ms"].shape == (rec.n_qps,)
    assert np.all(r["times_ms"] > 0)
    # settings given replace the run's: a tighter tolerance takes more iterations
    head = rec.take(slice(0, 60))
    tight = qp.replay_osqp(head, settings={"eps_abs": 1e-5, "eps_rel": 1e-5}, reps=1)
    assert tight["settings"]["eps_abs"] == 1e-5 and tight["iters"].sum() > head.iters.sum()


def test_cost_and_constraints_match_the_dense_qp(rec):
    for i in (0, 20, rec.n_qps - 1):
        P = rec.P(i).toarray()
        P = P + np.triu(P, 1).T
        z = rec.x[i]
        assert qp.qp_cost(rec, rec.x)[i] == pytest.approx(0.5 * z @ P @ z + rec.q[i] @ z,
                                                          rel=1e-12, abs=1e-15)
        Az = rec.A(i).toarray() @ z
        viol = np.max(np.maximum(np.maximum(rec.l[i] - Az, Az - rec.u[i]), 0.0))
        assert qp.qp_violation(rec, rec.x)[i] == pytest.approx(viol, rel=1e-9, abs=1e-15)


def test_reference_is_feasible_and_no_costlier_than_osqp(rec):
    # the cold start's QPs, and some on the ice (where a reference solve takes up to ~1 s)
    sub = rec.take(np.r_[0:40, 300:330])
    ref = qp.reference(sub)
    assert ref["violation"].max() <= 1e-8
    assert sum(s == "solved" for s in ref["status"]) >= 0.95 * sub.n_qps
    # A convex QP's optimum z* with multipliers y* (P z* + q + A'y* = 0, complementary) bounds
    # any z: f(z*) <= f(z) + sum_i |y*_i| viol_i(z). OSQP's loose solutions may violate the
    # constraints a little, so their cost can be below f(z*), but never below this bound.
    z = sub.x
    Az = qp.qp_activity(sub, z)
    viol = np.maximum(np.maximum(sub.l - Az, Az - sub.u), 0.0)
    bound = qp.qp_cost(sub, z) + np.sum(np.abs(ref["y"]) * viol, axis=1)
    assert np.all(ref["cost"] <= bound + 1e-7 * (1.0 + np.abs(ref["cost"])))
    # compared with itself, the reference differs by nothing
    same = qp.compare(sub, ref, {"ref": {**ref, "times_ms": np.ones(sub.n_qps)}})["ref"]
    assert same["max_abs_dz"]["max"] == 0.0 and same["max_rel_cost_diff"] == 0.0


def test_save_load_round_trips_exactly(rec, tmp_path):
    path = qp.save(rec, tmp_path / "qps.npz")
    with np.load(path, allow_pickle=False) as z:  # plain arrays only
        assert str(z["format"]) == qp.FORMAT
    back = qp.load(path)
    for name in (*qp._ONCE, *qp._PER_QP):
        a, b = getattr(rec, name), getattr(back, name)
        assert a.dtype == b.dtype and np.array_equal(a, b), name
    assert back.settings == rec.settings
    assert json.dumps(back.meta) == json.dumps(rec.meta)


def test_bad_input_is_one_line(tmp_path):
    np.savez(tmp_path / "other.npz", a=np.arange(3))
    (tmp_path / "text.npz").write_text("not a zip")
    for args, start in [
        (["--from", str(tmp_path / "other.npz")],
         f"Error: --from {tmp_path / 'other.npz'}: not a QP recording"),
        (["--from", str(tmp_path / "text.npz")],
         f"Error: --from {tmp_path / 'text.npz'}: not a QP recording"),
        (["--from", str(tmp_path / "none.npz")],
         f"Error: --from {tmp_path / 'none.npz'}: no such file"),
        (["--from", str(tmp_path / "other.npz"), "--speed", "20"],
         "Error: --speed cannot be combined with --from"),
        (["--speed", "0"], "Error: --speed scenario v_ref_mps must be in (0, 60]"),
        (["--speed", "-5"], "Error: --speed scenario v_ref_mps must be in (0, 60]"),
        (["--distance", "5000"], "Error: --distance scenario s0_m + distance_m must be <="),
        (["--record", "qps.csv"], "Error: --record must end in .npz"),
        (["--reps", "0"], "Error: --reps must be >= 1"),
        (["--scenario", "s3"], "Error: --scenario must be one of s1, s2"),
        (["--osqp", "tolerance=1"], "Error: --osqp tolerance is not an OSQP setting a route "
                                    "may change; allowed: eps_abs, eps_rel, max_iter"),
        (["--osqp", "max_iter=many"], "Error: --osqp max_iter must be int, got 'many'"),
        (["--osqp", "eps_abs=-1"], "Error: --osqp eps_abs must be > 0, got '-1'"),
        (["--osqp", "polishing=maybe"], "Error: --osqp polishing must be true or false"),
        (["--osqp", "rho=1", "--osqp", "rho=2"], "Error: --osqp gives rho twice"),
    ]:
        one_error_line(run_cli("bench", "qp", *args), start)


def test_json_has_the_documented_keys_and_a_file_replays_as_the_run(tmp_path):
    path = tmp_path / "short.npz"
    result = runner.invoke(app, ["bench", "qp", "--distance", "20", "--reps", "1", "--record",
                                 str(path), "--json"])
    assert result.exit_code == 0, result.output
    d = json.loads(result.stdout)
    assert set(d) == {
        "command", "source", "saved_to", "scenario", "v_ref_mps", "distance_m", "run_status",
        "record_wall_s", "n_qps", "n_solvers", "osqp_settings", "reps", "recorded",
        "replay_matches_recording", "reference", "routes"}
    assert d["command"] == (f"drifteval bench qp --scenario s2 --speed 25 --distance 20 "
                            f"--record {path} --reps 1")
    assert set(d["replay_matches_recording"]) == {"x_identical", "max_abs_dx",
                                                  "iters_identical", "same_every_pass"}
    assert d["replay_matches_recording"]["x_identical"]
    assert set(d["reference"]) == {"settings", "status", "polished", "iters", "max_violation",
                                   "wall_s"}
    route = d["routes"]["osqp"]
    assert set(route) == {"time_ms", "iters", "at_iter_cap", "status", "max_abs_dz",
                          "max_rel_cost_diff", "max_violation", "settings"}
    assert set(route["time_ms"]) == {"median", "p90", "p99", "max", "mean"}
    assert d["n_qps"] == qp.load(path).n_qps > 0
    again = runner.invoke(app, ["bench", "qp", "--from", str(path), "--reps", "1", "--json"])
    assert again.exit_code == 0, again.output
    e = json.loads(again.stdout)
    assert e["source"] == str(path) and "saved_to" not in e
    for key in ("iters", "at_iter_cap", "status", "max_abs_dz", "max_rel_cost_diff"):
        assert e["routes"]["osqp"][key] == route[key], key
    text = runner.invoke(app, ["bench", "qp", "--from", str(path), "--reps", "1"])
    assert text.exit_code == 0 and text.stdout.startswith(
        f"drifteval bench qp --from {path} --reps 1\n")


def test_a_route_with_other_settings_is_measured_beside_the_runs(rec):
    """``--osqp KEY=VALUE``: a second replay with the settings changed, compared with the same
    reference; a cap of 5 iterations stops every warm QP there, and its solutions differ."""
    head = rec.take(slice(0, 40))
    d = qp.run_qp_bench(recording=head, reps=1, osqp_settings={"max_iter": 5})
    assert list(d["routes"]) == ["osqp", "osqp with max_iter=5"]
    capped = d["routes"]["osqp with max_iter=5"]
    assert capped["settings"] == {"max_iter": 5} and capped["iters"]["max"] == 5
    assert capped["at_iter_cap"] > d["routes"]["osqp"]["at_iter_cap"]
    assert capped["max_abs_dz"]["max"] > d["routes"]["osqp"]["max_abs_dz"]["max"]
    assert d["command"].endswith("--osqp max_iter=5 --reps 1")
    assert "osqp with max_iter=5 (the run's settings but max_iter=5)" in qp.format_qp_bench(d)
