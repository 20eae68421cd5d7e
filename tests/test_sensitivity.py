"""Sensitivity study, calibration and the calibrated preset.

- the screening design is a function of the spec alone, and a study killed with SIGKILL and
  resumed gives the same design points and the same Morris indices as an uninterrupted one;
- a parameter range outside what the car, an option or the scenario allows is refused;
- the Morris analysis recovers known effects, and leaves out (or refuses) trajectories with a
  failed run;
- the calibration's proposals are seeded: a calibration stopped and resumed proposes what an
  uninterrupted one does, and a trial left running by a killed process is evaluated again;
- the preset ``lc500-paper`` is selectable from a spec and the CLI and recorded in rows;
- the calibrated car reproduces its S2 rear-patch targets within the stated tolerances (slow).
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from drifteval.analysis import calibration as cal
from drifteval.analysis import sensitivity as sens
from drifteval.campaign import expand
from drifteval.campaign.spec import SpecError, parse_campaign
from drifteval.vehicle import params as vehicle_params

ROOT = Path(__file__).resolve().parent.parent
SPEC_S2 = ROOT / "campaigns" / "sensitivity-s2.toml"

TINY = """
[campaign]
name = "tiny-sens"
seed = 7
trace_every = 1

[scenario]
kind = "s2"
distance_m = 200

[ice]
patches = [ { axle = "front", start_m = 147, length_m = 10 } ]

[grid]
controller = ["esc"]
v_ref_mps = [25]

[sensitivity]
trajectories = 3
levels = 4
parameters = { "vehicle.C_r" = [90e3, 150e3], "esc.k_lk_radpm" = [0.04, 0.07] }
"""


# -- design -------------------------------------------------------------------------------------


def test_design_is_a_function_of_the_spec():
    c = parse_campaign(SPEC_S2.read_text(), str(SPEC_S2))
    X = expand.design(c)
    k = len(c.sensitivity.parameters)
    assert X.shape == (c.sensitivity.trajectories * (k + 1), k) == (c.sets, k)
    # a fresh process (no cached design) draws the same points
    code = ("import json, sys; from drifteval.campaign.spec import load_campaign; "
            "from drifteval.campaign.expand import design; "
            f"print(json.dumps(design(load_campaign({str(SPEC_S2)!r})).tolist()))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, cwd=ROOT)
    np.testing.assert_array_equal(np.array(json.loads(out.stdout)), X)
    # every point inside its declared range; a Morris trajectory moves one parameter per step
    lo = np.array([p[1] for p in c.sensitivity.parameters])
    hi = np.array([p[2] for p in c.sensitivity.parameters])
    assert np.all(X >= lo - 1e-9) and np.all(X <= hi + 1e-9)
    for t in range(c.sensitivity.trajectories):
        steps = np.diff(X[t * (k + 1):(t + 1) * (k + 1)], axis=0)
        assert np.all(np.count_nonzero(steps, axis=1) == 1)
        assert sorted(int(np.flatnonzero(s)[0]) for s in steps) == list(range(k))


def test_every_screened_range_names_its_source():
    """Each parameter line of the screening spec sits under a comment block naming a source
    or saying "estimate" (every range justified)."""
    text = SPEC_S2.read_text()
    body = text.split("[sensitivity.parameters]", 1)[1]
    blocks = re.split(r"\n(?=# ---)", body)
    c = parse_campaign(text, str(SPEC_S2))
    names = [n for n, _, _ in c.sensitivity.parameters]
    seen = []
    for block in blocks:
        params = re.findall(r'^"([^"]+)"\s*=', block, flags=re.M)
        if not params:
            continue
        comment = " ".join(line for line in block.splitlines() if line.lstrip().startswith("#"))
        assert re.search(r"estimate|Djeumou|DDL|Kapania|paper|Table I|Sec\.", comment), params
        seen += params
    assert seen == names and len(names) == 27


@pytest.mark.parametrize("parameter, bounds, expect", [
    ("vehicle.C_r", "[-1e3, 1e5]", "vehicle C_r must be > 0"),
    ("vehicle.f_eng", "[0.2, 1.4]", "vehicle f_eng must be in [0, 1]"),
    ("mpc.mu_plan", "[0.3, 2.0]", "mu_plan"),
    ("esc.k_esc_Nm_per_radps", "[-10, 100]", "k_esc_Nm_per_radps"),
    ("mpc.nope", "[1, 2]", "unknown numeric option of arm 'mpc'"),
    ("ice.patches[0].length_m", "[0, 10]", "length > 0"),
    ("ice.patches[0].start_m", "[100, 5000]", "beyond the road"),
    ("scenario.base_mu", "[0.3, 2.5]", "base_mu"),
    ("vehicle.C_r", "[2e5, 1e5]", "low < high"),
])
def test_a_parameter_outside_its_range_is_refused(parameter, bounds, expect):
    text = TINY.replace('controller = ["esc"]', 'controller = ["mpc", "esc"]').replace(
        '"vehicle.C_r" = [90e3, 150e3]', f'"{parameter}" = {bounds}')
    with pytest.raises(SpecError) as err:
        parse_campaign(text, "x.toml")
    assert expect in str(err.value) and str(err.value).startswith("x.toml: [")


def test_a_calibration_range_outside_what_is_allowed_is_refused():
    base = ('[calibration]\nname = "c"\nseed = 1\ntrials = 2\n[calibration.parameters]\n')
    for line, expect in ((('"vehicle.h_cg" = [-0.1, 0.5]', "vehicle h_cg must be > 0")),
                         ('"mpc.W_e" = [-1, 5]', "W_e"),
                         ('"s2.patches[1].length_m" = [5, 5000]', "beyond the road"),
                         ('"s2.patches[3].length_m" = [5, 10]', "j in 0, 1, 2"),
                         ('"mpc.S_delta" = [0, 3, "log"]', "log range needs low > 0")):
        with pytest.raises(cal.CalibrationError, match=re.escape(expect)):
            cal.parse_calibration(base + line + "\n", "c.toml")


# -- analysis on known functions --------------------------------------------------------------


def _fake_outputs(c, y_of_x, status=None):
    X = expand.design(c)
    lo = np.array([p[1] for p in c.sensitivity.parameters])
    hi = np.array([p[2] for p in c.sensitivity.parameters])
    U = (X - lo) / (hi - lo)
    return pd.DataFrame({"run_id": [f"r{i}" for i in range(len(X))], "arm": "esc",
                         "v_ref_mps": 25.0, "ice_set": np.arange(len(X)),
                         "status": status if status is not None else "ok", "y": y_of_x(U)})


def test_morris_recovers_a_linear_effect_and_drops_failed_trajectories():
    c = parse_campaign(TINY.replace("trajectories = 3", "trajectories = 6"), "t.toml")
    out = _fake_outputs(c, lambda U: 3.0 * U[:, 0] - 0.5 * U[:, 1])
    table, notes = sens.analyse(c, out, columns=["y"])
    t = table.set_index("parameter")
    assert t.loc["vehicle.C_r", "mu_star"] == pytest.approx(3.0)
    assert t.loc["vehicle.C_r", "mu"] == pytest.approx(3.0)
    assert t.loc["esc.k_lk_radpm", "mu"] == pytest.approx(-0.5)
    assert t.loc["vehicle.C_r", "sigma"] == pytest.approx(0.0, abs=1e-12)
    assert list(table["rank"]) == [1, 2] and not notes
    # a run the controller or plant ended is an outcome: its trajectory stays
    status = np.array(["ok"] * len(out), dtype=object)
    status[4] = "diverged"
    table, notes = sens.analyse(c, _fake_outputs(c, lambda U: U[:, 0], status), columns=["y"])
    assert set(table["n_trajectories"]) == {6} and not notes
    # a run the harness lost drops its whole trajectory (k + 1 = 3 points), with a note
    status[4] = "worker_died"
    table, notes = sens.analyse(c, _fake_outputs(c, lambda U: U[:, 0], status), columns=["y"])
    assert set(table["n_trajectories"]) == {5} and "trajectories [1]" in notes[0]
    assert "1 worker_died" in notes[0]
    with pytest.raises(sens.SensitivityError, match="set 4 \\(worker_died\\)"):
        sens.analyse(c, _fake_outputs(c, lambda U: U[:, 0], status), columns=["y"],
                     incomplete="refuse")
    # a missing run too
    missing = _fake_outputs(c, lambda U: U[:, 0]).drop(index=[0])
    table, notes = sens.analyse(c, missing, columns=["y"])
    assert set(table["n_trajectories"]) == {5} and "1 missing" in notes[0]


def test_regions_of_the_paper_patches():
    c = parse_campaign(SPEC_S2.read_text(), str(SPEC_S2))
    assert sens.regions(c) == [("front", 147.0, 415.0), ("rear", 415.0, 600.0),
                               ("both", 600.0, float("inf"))]


# -- a real study: SIGKILL and resume ----------------------------------------------------------


def _runs_done(folder: Path) -> int:
    runs = folder / "runs"
    return len(list(runs.glob("*.parquet"))) if runs.is_dir() else 0


@pytest.mark.slow
def test_a_killed_and_resumed_study_gives_the_same_indices(tmp_path):
    from drifteval.campaign.launch import launch

    # MPC runs, one task each, so that a kill after two stored runs lands mid-study (the 9 ESC
    # runs of TINY are one device batch of BATCH_LANES: stored together, nothing to land between)
    text = TINY.replace('controller = ["esc"]', 'controller = ["mpc"]').replace(
        '"esc.k_lk_radpm" = [0.04, 0.07]', '"mpc.W_e" = [1, 20]')
    spec = tmp_path / "tiny.toml"
    spec.write_text(text)
    c = parse_campaign(text, str(spec))
    assert c.n_runs == 9 and c.controllers == ("mpc",)
    # uninterrupted reference
    launch(c, tmp_path / "ref", jobs=1, log=lambda _: None)
    ref = sens.analyse_folder(tmp_path / "ref" / c.name)
    # killed after some runs, then resumed
    env = {**os.environ, "DRIFTEVAL_COMPACT_MIN_FILES": "1000"}
    cli = [sys.executable, "-m", "drifteval.cli", "run", str(spec), "--results",
           str(tmp_path / "killed"), "--jobs", "1"]
    proc = subprocess.Popen(cli, cwd=ROOT, env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)
    folder = tmp_path / "killed" / c.name
    deadline = time.monotonic() + 240
    while _runs_done(folder) < 2 and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    n_before = _runs_done(folder)
    assert 0 < n_before < c.n_runs, "the kill should land mid-study"
    # allow_code_change: this process hashed the sources when it first launched (cached), and
    # a checkout edited meanwhile would refuse the resume; provenance is tested elsewhere
    report = launch(c, tmp_path / "killed", jobs=1, log=lambda _: None, allow_code_change=True)
    assert report.n_done_before == n_before and report.n_ran == c.n_runs - n_before
    res = sens.analyse_folder(folder)
    # same design points in the rows (checked by analyse_folder), same indices
    pd.testing.assert_frame_equal(res.table, ref.table)
    np.testing.assert_array_equal(res.X, expand.design(c))
    assert res.notes == ref.notes == []


# -- calibration: seeded and resumable ---------------------------------------------------------


CAL = """
[calibration]
name = "fake"
seed = 5
trials = 6
startup_trials = 3
[calibration.parameters]
"vehicle.C_r" = [80e3, 160e3]
"mpc.S_delta" = [0.1, 3.0, "log"]
"s2.patches[1].length_m" = [5, 15]
"""


def _fake_evaluate(spec, values, trials_dir, *, jobs=1, log=None):
    v = ((values["vehicle.C_r"] - 1.2e5) / 4e4) ** 2 + (np.log(values["mpc.S_delta"])) ** 2 + (
        (values["s2.patches[1].length_m"] - 12.0) / 5.0) ** 2
    return {"outputs": {"run_ids": [], "x": 1.0}, "terms": {"fake": float(v)}, "value": float(v),
            "folders": {}, "cpu_s": 0.0}


def test_calibration_is_seeded_and_resumes(tmp_path, monkeypatch):
    monkeypatch.setattr(cal, "evaluate", _fake_evaluate)
    spec = cal.parse_calibration(CAL, "fake.toml")
    whole = cal.calibrate(spec, tmp_path / "a", log=lambda _: None)
    assert whole.n_complete == 6
    # in two goes: 4 trials, then up to 6
    cal.calibrate(spec, tmp_path / "b", trials=4, log=lambda _: None)
    parts = cal.calibrate(spec, tmp_path / "b", log=lambda _: None)
    cols = [c for c in whole.table.columns if c.startswith("p:")]
    pd.testing.assert_frame_equal(whole.table[cols], parts.table[cols])
    assert parts.best_values == whole.best_values
    # a trial left RUNNING (its process killed) is evaluated again with its values
    import optuna

    study = cal.load_study(tmp_path / "b" / spec.folder_name)
    stale = study.ask(cal._distributions(spec))
    params = dict(stale.params)
    more = cal.calibrate(spec, tmp_path / "b", trials=7, log=lambda _: None)
    assert more.notes == [f"trial {stale.number} resumed"]
    row = more.table.set_index("trial").loc[stale.number]
    assert row["state"] == "COMPLETE"
    assert {k: row[f"p:{k}"] for k in params} == params
    assert more.n_complete == 7 and optuna.__version__


def test_an_interrupted_trial_is_not_told_and_resumes(tmp_path, monkeypatch):
    """Ctrl-C in a trial's campaign: no objective from its partial folder, the calibration
    stops (the CLI with exit 130 and one line), and the next one evaluates that trial again."""
    from types import SimpleNamespace

    from typer.testing import CliRunner

    import drifteval.campaign.launch as launch_module
    from drifteval.cli import app

    launched = []

    def interrupted_launch(campaign, results, **kwargs):
        launched.append(campaign.name)
        return SimpleNamespace(interrupted=True, folder=Path(results) / campaign.name)

    monkeypatch.setattr(launch_module, "launch", interrupted_launch)
    spec_path = tmp_path / "fake.toml"
    spec_path.write_text(CAL)
    result = CliRunner().invoke(app, ["calibrate", str(spec_path), "--results",
                                      str(tmp_path / "r")])
    assert result.exit_code == 130, result.output
    assert result.stderr.strip().splitlines() == [
        "Error: interrupted; completed trials and the runs of the current one are kept, "
        f"resume with: drifteval calibrate {spec_path}"]
    assert len(launched) == 1  # the trial's other campaigns were not started
    spec = cal.parse_calibration(CAL, "fake.toml")
    study = cal.load_study(tmp_path / "r" / spec.folder_name)
    assert [t.state.name for t in study.trials] == ["RUNNING"]  # not told
    monkeypatch.setattr(cal, "evaluate", _fake_evaluate)
    again = cal.calibrate(spec, tmp_path / "r", trials=1, log=lambda _: None)  # lock released
    assert again.notes == ["trial 0 resumed"] and again.n_complete == 1


# -- the preset ------------------------------------------------------------------------------


def test_the_paper_preset_is_selectable_and_recorded(tmp_path):
    from drifteval.campaign.runner import config_columns

    assert "lc500-paper" in vehicle_params.PRESETS
    car = vehicle_params.PRESETS["lc500-paper"]
    assert car.validate() is car and car != vehicle_params.LC500
    text = TINY.replace("[sensitivity]", '[vehicle]\npreset = "lc500-paper"\n\n[sensitivity]')
    c = parse_campaign(text, "p.toml")
    assert c.vehicle_preset == "lc500-paper"
    runs = expand.expand(c)
    for r in runs:
        scenario_car = r.scenario.vehicle
        for name in vehicle_params.FIELDS:
            if name != "C_r":  # the design varies C_r
                assert getattr(scenario_car, name) == getattr(car, name)
        assert config_columns(r)["vehicle_preset"] == "lc500-paper"


@pytest.mark.slow
def test_the_cli_simulates_the_paper_preset(tmp_path):
    from typer.testing import CliRunner

    from drifteval.cli import app
    from drifteval.sim.closed_loop import read_trace

    trace = tmp_path / "run.parquet"
    result = CliRunner().invoke(app, ["simulate", "--scenario", "s2", "--controller", "esc",
                                      "--vehicle-preset", "lc500-paper", "--trace", str(trace),
                                      "--json"])
    assert result.exit_code == 0, result.output
    _, scenario = read_trace(trace)
    assert scenario.vehicle == vehicle_params.PRESETS["lc500-paper"]
    bad = CliRunner().invoke(app, ["simulate", "--vehicle-preset", "lc600"])
    assert bad.exit_code == 2 and "lc500-paper" in bad.stderr


@pytest.mark.slow
def test_the_calibrated_car_reproduces_its_s2_rear_patch_targets():
    """campaigns/s2-lc500-paper.toml (the calibrated car, options and patch lengths) against
    the paper's S2 rear-patch numbers, with the tolerances the calibration was judged by
    (drifteval.analysis.calibration.TARGETS scales): MPC max |e - e_ref| 0.37 +- 0.1 m, ESC
    1.6 +- 0.3 m, at least 3x the MPC's (paper 4.3x); the MPC drifts past 15 deg (the paper's
    40 deg is out of reach within the justified ranges: calibrated 20.2 deg), and corrects the
    front and both-axle patches within 0.4 m."""
    from drifteval.sim.closed_loop import run

    spec = ROOT / "campaigns" / "s2-lc500-paper.toml"
    c = parse_campaign(spec.read_text(), str(spec))
    out = {}
    for r in expand.expand(c):
        outcome = run(r.scenario, r.controller, trace_every=1, **r.controller_options)
        assert outcome.status == "ok", outcome.message
        out[r.arm_name] = sens.trace_region_outputs(outcome.trace, r.scenario, sens.regions(c))
    mpc, esc = out["mpc"], out["esc"]
    assert mpc["rear_max_abs_lat_err_m"] == pytest.approx(0.37, abs=0.1)
    assert esc["rear_max_abs_lat_err_m"] == pytest.approx(1.6, abs=0.3)
    assert esc["rear_max_abs_lat_err_m"] > 3.0 * mpc["rear_max_abs_lat_err_m"]
    assert 15.0 < mpc["rear_max_abs_beta_deg"] <= 40.0
    assert mpc["front_max_abs_lat_err_m"] < 0.4 and mpc["both_max_abs_lat_err_m"] < 0.4


def test_s3_cost_terms_add_up_to_the_ocp_cost_and_sides_are_told_apart():
    """The split of eq. (5) used to explain the S3 escape side sums to the OCP's cost, and a
    plan passing the other car at larger e is on its left."""
    from drifteval.analysis import s3_sides
    from drifteval.control.mpc import ocp
    from drifteval.control.mpc.params import MPCParams

    mp = MPCParams()
    rng = np.random.default_rng(3)
    Z = rng.normal(size=(mp.N + 1, ocp.NZ))
    Z[:, 6] = 300.0 + 25.0 * mp.dt_s * np.arange(mp.N + 1)  # s along the horizon
    P = np.zeros((mp.N + 1, ocp.NP))
    P[:, ocp.P_VREF], P[:, ocp.P_EREF] = 25.0, -1.85
    P[:, ocp.P_OBS_ON], P[:, ocp.P_OBS_E], P[:, ocp.P_OBS_THETA] = 1.0, -1.0, np.pi
    P[:, ocp.P_OBS_S] = 400.0 - 25.0 * mp.dt_s * np.arange(mp.N + 1)
    terms = s3_sides.term_costs(mp, Z, P)
    assert set(terms) == set(s3_sides.TERMS)
    assert sum(terms.values()) == pytest.approx(float(ocp.cost(mp, Z, P)), rel=1e-12)
    Z[:, 8] = 1.5
    assert s3_sides.side_of_plan(mp, Z, P) == "left"
    Z[:, 8] = -3.5
    assert s3_sides.side_of_plan(mp, Z, P) == "right"
