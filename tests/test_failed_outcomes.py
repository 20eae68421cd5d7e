"""A failed controller is an outcome, not a missing row: a run the controller or the plant ended
(``solver_failed``, ``diverged``, ``error`` with metrics) counts in every median, count and
paired test of Table I, the S3 table, the statistics and the report, marked as ended; a run the
harness lost (``worker_died``, ``timeout``) or a row without metrics is left out and counted as
lost. Synthetic rows written straight into a campaign folder (no simulation), plus one short
closed-loop campaign whose controller spins the car off the road and then fails its solve."""

import json
import math
import re

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from drifteval.analysis import stats
from drifteval.campaign.aggregate import summary_table, table_title
from drifteval.campaign.launch import load_folder_campaign
from drifteval.campaign.store import TIMEOUT, WORKER_DIED, CampaignStore
from drifteval.cli import app
from drifteval.pages import report
from tests.helpers import blank_metrics, write_folder

runner = CliRunner()
SPEC = """
[campaign]
name = "ended"
seed = 3
description = "synthetic rows with ended and lost runs"

[scenario]
kind = "s2"

[ice]
sets = 8
patches = [
  { axle = "rear", start_m = 415, length_m = { uniform = [5, 15] } },
]

[grid]
controller = ["mpc", "esc"]
v_ref_mps = [25]
"""
S3_SPEC = """
[campaign]
name = "ended3"
seed = 4

[scenario]
kind = "s3"

[ice]
sets = 6

[grid]
controller = ["mpc", "esc"]
v_ref_mps = [25]
"""
# (arm, ice set) -> how the run ended. mpc set 0: the MPC spun off the road (6 m off the lane
# centre) and then failed its solve; esc set 4: the plant diverged after 2.5 m. Lost: mpc set 1
# (timeout), esc set 2 (worker died), mpc set 3 (an error raised before the run started: no
# metrics).
SOLVER_FAILED = ("mpc", 0)
DIVERGED = ("esc", 4)
LOST = {("mpc", 1): TIMEOUT, ("esc", 2): WORKER_DIED, ("mpc", 3): "error"}
FAILED_MAX_ERR, DIVERGED_MAX_ERR = 6.0, 2.5


def s2_metrics(spec):
    """ok runs: mpc max error 0.2 + 0.1 i, esc twice that (never departed); then the ended and
    lost runs of SOLVER_FAILED, DIVERGED and LOST."""
    i, arm = spec.ice_set, spec.arm
    max_err = (0.2 + 0.1 * i) * (1.0 if arm == "mpc" else 2.0)
    row = {**blank_metrics(), "mean_abs_lat_err_m": max_err / 10.0, "max_abs_lat_err_m": max_err,
           "max_abs_beta_deg": 5.0, "distance_m": 800.0}
    if (arm, i) == SOLVER_FAILED:
        row.update(mean_abs_lat_err_m=1.3, max_abs_lat_err_m=FAILED_MAX_ERR, max_abs_beta_deg=47.0,
                   distance_m=420.0, status="solver_failed",
                   message="controller step failed at t = 17.1 s: SQPFailed: 5 failed replans",
                   error="controller step failed")
    if (arm, i) == DIVERGED:
        row.update(max_abs_lat_err_m=DIVERGED_MAX_ERR, mean_abs_lat_err_m=0.4,
                   max_abs_beta_deg=80.0, status="diverged",
                   message="ego state diverged at t = 17.4 s", error="diverged")
    if (arm, i) in LOST:
        status = LOST[arm, i]
        row.update({m: math.nan for m in ("mean_abs_lat_err_m", "max_abs_lat_err_m",
                                          "max_abs_beta_deg", "distance_m")},
                   status=status, message=f"run ended: {status}", error=status)
    row["departed"] = bool(row["max_abs_lat_err_m"] > 1.85)
    return row


@pytest.fixture(scope="module")
def s2(tmp_path_factory):
    folder, rows = write_folder(tmp_path_factory.mktemp("results") / "ended", SPEC, s2_metrics)
    t1 = summary_table(load_folder_campaign(folder), CampaignStore(folder)).set_index("arm")
    return {"folder": folder, "rows": rows, "t1": t1}


def run_id(rows, arm, ice_set):
    return rows[(rows.arm == arm) & (rows.ice_set == ice_set)].run_id.item()


def section(page: str, title: str, tag: str = "h2") -> str:
    start = page.index(f"<{tag}>{title}")
    end = page.find(f"<{tag}>", start + 4)
    return " ".join(page[start:end if end > 0 else None].split())


# -- Table I -------------------------------------------------------------------------------------


def test_a_solver_failed_run_off_the_road_counts_as_departed_in_table_one(s2):
    t1 = s2["t1"]
    # the MPC's only departure is the run that spun off the road and then failed its solve
    assert t1.loc["mpc", "n_departed"] == 1 and t1.loc["esc", "n_departed"] == 1  # esc: diverged
    assert t1.loc["mpc", "n_beta_over_10deg"] == 1 and t1.loc["esc", "n_beta_over_10deg"] == 1
    assert t1.loc["mpc", "n_ok"] == 5 and t1.loc["mpc", "n_ended"] == 1
    assert t1.loc["esc", "n_ok"] == 6 and t1.loc["esc", "n_ended"] == 1


def test_medians_include_the_ended_runs_values(s2):
    rows, t1 = s2["rows"], s2["t1"]
    for arm in ("mpc", "esc"):
        mine = rows[rows.arm == arm]
        counted = mine[mine.status.isin(["ok", "solver_failed", "diverged"])]
        ok = mine[mine.status == "ok"]
        for col in ("max_abs_lat_err_m", "mean_abs_lat_err_m"):
            got = t1.loc[arm, f"median_{col}"]
            assert got == pytest.approx(np.median(counted[col]))
            assert got != pytest.approx(np.median(ok[col]))  # the ended run moves the median


def test_lost_runs_are_left_out_and_counted(s2):
    t1 = s2["t1"]
    assert t1.loc["mpc", "n_lost"] == 2 and t1.loc["esc", "n_lost"] == 1  # timeout + error; died
    # n_failed keeps its meaning: every finished run that is not ok
    assert (t1.n_failed == t1.n_ended + t1.n_lost).all()
    assert (t1.n_ok + t1.n_ended + t1.n_lost == t1.n_done).all() and (t1.n_done == 8).all()
    frame = t1.reset_index()
    frame.attrs = t1.attrs
    title = table_title(load_folder_campaign(s2["folder"]), frame)
    assert "medians and counts over ok and controller-ended runs, 2 ended" in title
    assert "(solver_failed 1, diverged 1)" in title or "(diverged 1, solver_failed 1)" in title
    assert "3 lost runs left out" in title
    for part in ("timeout 1", "worker_died 1", "error without metrics 1"):
        assert part in title


def test_the_table_command_shows_the_new_columns_and_title(s2):
    result = runner.invoke(app, ["table", str(s2["folder"]), "--format", "json"])
    assert result.exit_code == 0, result.output
    table = {r["arm"]: r for r in json.loads(result.stdout)}
    assert table["mpc"]["n_departed"] == 1 and table["esc"]["n_departed"] == 1
    assert [(table[a]["n_ok"], table[a]["n_ended"], table[a]["n_lost"], table[a]["n_failed"],
             table[a]["n_departed"]) for a in ("mpc", "esc")] == [(5, 1, 2, 3, 1), (6, 1, 1, 2, 1)]
    text = runner.invoke(app, ["table", str(s2["folder"])]).stdout
    assert "3 lost runs left out" in text.splitlines()[0]
    assert {"n_ended", "n_lost"} <= set(text.splitlines()[1].split())


def test_s3_an_ended_run_that_collided_counts_as_collided(tmp_path):
    def s3_metrics(spec):
        row = {**blank_metrics(), "min_clearance_m": 1.0 + spec.ice_set, "collided": False,
               "max_off_road_m": 0.0, "max_abs_beta_deg": 3.0, "max_abs_lat_err_m": 0.5,
               "mean_abs_lat_err_m": 0.1}
        if spec.arm == "mpc" and spec.ice_set == 0:  # the MPC hit the car, then failed its solve
            row.update(min_clearance_m=0.0, collided=True, max_off_road_m=1.2,
                       max_abs_beta_deg=35.0, status="solver_failed", message="solver failed")
        if spec.arm == "mpc" and spec.ice_set == 1:
            row.update({m: math.nan for m in ("min_clearance_m", "max_off_road_m",
                                              "max_abs_lat_err_m", "mean_abs_lat_err_m",
                                              "max_abs_beta_deg")}, status=TIMEOUT)
        return row

    folder, rows = write_folder(tmp_path / "ended3", S3_SPEC, s3_metrics)
    t1 = summary_table(load_folder_campaign(folder), CampaignStore(folder)).set_index("arm")
    mpc = t1.loc["mpc"]
    assert mpc.n_collided == 1 and mpc.n_beta_over_10deg == 1
    assert (mpc.n_ok, mpc.n_ended, mpc.n_lost, mpc.n_failed) == (4, 1, 1, 2)
    # clearances 0 (ended), 3, 4, 5, 6: the median is over the five, not the four ok ones
    assert mpc.median_min_clearance_m == pytest.approx(4.0)
    assert mpc.median_max_off_road_m == pytest.approx(0.0)


# -- statistics ----------------------------------------------------------------------------------


def test_outcome_classifies_ok_ended_and_lost_rows(s2):
    rows = s2["rows"]
    kinds = stats.outcome(rows)
    by_status = dict(zip(rows.status + "/" + rows.max_abs_lat_err_m.notna().astype(str), kinds))
    assert by_status == {"ok/True": "ok", "solver_failed/True": "ended", "diverged/True": "ended",
                         "timeout/False": "lost", "worker_died/False": "lost",
                         "error/False": "lost"}
    ended_with_metrics = pd.DataFrame({"status": ["error"], "max_abs_lat_err_m": [3.0]})
    assert stats.outcome(ended_with_metrics).tolist() == ["ended"]
    assert len(stats.counted_runs(rows)) == 16 - 3 and len(stats.lost_runs(rows)) == 3


def test_paired_tests_count_the_ended_run_and_drop_the_lost_pairs(s2):
    runs = stats.load_runs(s2["folder"])
    pt = stats.paired_tests(runs, "esc", arms=["mpc", "esc"]).set_index("metric")
    row = pt.loc["max_abs_lat_err_m"]
    # units 1, 2, 3 have a lost run (mpc timeout, esc worker died, mpc error without metrics);
    # unit 0 pairs the departed solver_failed run (6 m) with esc's 0.4 m, unit 4 mpc's 0.6 m with
    # esc's diverged 2.5 m
    assert row.n_pairs == 5 and row.n_lost_pairs == 3
    assert row.n_arm_ended == 1 and row.n_baseline_ended == 1
    assert row.n_arm_lower == 4  # mpc lower on every unit but the one it spun off the road
    diffs = sorted([FAILED_MAX_ERR - 0.4, 0.6 - DIVERGED_MAX_ERR]
                   + [(0.2 + 0.1 * i) - 2 * (0.2 + 0.1 * i) for i in (5, 6, 7)])
    assert row.median_diff == pytest.approx(np.median(diffs))


def test_median_cis_and_count_cis_are_over_ok_and_ended_runs(s2):
    runs = stats.load_runs(s2["folder"])
    ci = stats.median_ci_table(runs).set_index(["arm", "metric"])
    sel = ci.loc[("mpc", "max_abs_lat_err_m")]
    assert sel["n"] == 6 and sel["n_ended"] == 1
    mpc = runs[(runs.arm == "mpc") & runs.status.isin(["ok", "solver_failed"])]
    assert sel["median"] == pytest.approx(np.median(mpc.max_abs_lat_err_m))
    cis = stats.with_exact_intervals(s2["t1"].reset_index()).set_index("arm")
    _, lo, hi = stats.proportion_ci(1, 6)  # 1 departed out of 5 ok + 1 ended
    assert cis.loc["mpc", "p_departed"] == pytest.approx(1 / 6)
    assert cis.loc["mpc", "p_departed_ci_low"] == pytest.approx(lo)
    assert cis.loc["mpc", "p_departed_ci_high"] == pytest.approx(hi)


# -- the report ----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def page(s2, tmp_path_factory):
    out = tmp_path_factory.mktemp("report") / "r.html"
    return report.build_report(s2["folder"], out, n_outliers=4,
                               trace_figures=False).read_text(encoding="utf-8")


def test_report_per_arm_numbers_count_the_departed_solver_failed_run(s2, page):
    table = section(page, "Table I")
    t1 = s2["t1"]
    for arm in ("mpc", "esc"):
        share, lo, hi = (report._percent(x) for x in
                         stats.proportion_ci(t1.loc[arm, "n_departed"], 6 if arm == "mpc" else 7))
        assert f'1 <span class="ci">{share} [{lo}, {hi}]</span>' in table
        assert f"{t1.loc[arm, 'median_max_abs_lat_err_m']:.3f}" in table
    assert "<th class=\"num\">ended</th>" in table and "<th class=\"num\">lost</th>" in table
    arms = section(page, "Arms").split("<tbody>")[1]
    mpc = re.search(r'>mpc</span>.*?</tr>', arms).group(0)
    assert re.search(r'<td class="num">1 <span class="ci">\(1 solver_failed\)</span></td>', mpc)
    assert "(1 error without metrics, 1 timeout)" in mpc
    esc = re.search(r'>esc</span>.*?</tr>', arms).group(0)
    assert "(1 diverged)" in esc and "(1 worker_died)" in esc


def test_report_marks_the_ended_runs_and_lists_the_lost_ones_apart(s2, page):
    rows = s2["rows"]
    failed = section(page, "Failed runs")
    ended = section(failed, "Ended by the controller or the plant", "h3")
    lost = section(failed, "Lost: left out", "h3")
    assert run_id(rows, *SOLVER_FAILED) in ended and run_id(rows, *DIVERGED) in ended
    assert "6.000" in ended and "yes" in ended  # the solver_failed run's error, departed
    for key in LOST:
        assert run_id(rows, *key) in lost and run_id(rows, *key) not in ended
    paired = section(page, "Paired tests")
    assert '(1 / 1 <span class="ended"' in paired and "3 lost)" in paired
    outliers = section(page, "Outliers")
    assert re.search(r'solver_failed <span class="ended"', outliers)  # the worst run, marked
    assert "over the ok and the ended runs" in section(page, "Medians with bootstrap")


# -- the closed loop: an ended run carries its metrics ---------------------------------------------


class _SolverFailed(RuntimeError):
    status = "solver_failed"


class _SteerOffThenFail:
    """ESC for 1 s, then full left steer for 2 s (the car spins off the road), then a solve
    that cannot be recovered (an MPC's ``solver_failed``)."""

    def __init__(self, inner):
        self.inner, self.name, self.n = inner, "steer_off", 0

    def init(self, scenario):
        self.n = 0
        return self.inner.init(scenario)

    def step(self, state, meas):
        from drifteval.control.base import Command

        self.n += 1
        if self.n >= 150:
            raise _SolverFailed("no feasible QP after 5 replans")
        cmd, state, info = self.inner.step(state, meas)
        if self.n >= 50:
            u0, u1 = np.array(cmd.u_start, float), np.array(cmd.u_end, float)
            u0[0] = u1[0] = 0.15
            cmd = Command(u0, u1)
        return cmd, state, info

    def summary(self, state):
        return self.inner.summary(state)


def make_steer_off(scenario=None, **options):
    from drifteval.control.esc import make_esc

    return _SteerOffThenFail(make_esc(scenario, **options))


@pytest.mark.slow
def test_a_run_that_spun_off_and_failed_its_solve_is_a_departed_row_in_the_table(tmp_path,
                                                                                 register_controller):
    register_controller("steer_off", "tests.test_failed_outcomes:make_steer_off")
    spec = tmp_path / "c.toml"
    spec.write_text("""
[campaign]
name = "c"
seed = 1
[scenario]
kind = "s2"
distance_m = 150
[ice]
sets = 1
[grid]
controller = ["steer_off"]
v_ref_mps = [20]
""")
    res = tmp_path / "results"
    result = runner.invoke(app, ["run", str(spec), "--results", str(res), "--jobs", "1"])
    assert result.exit_code == 0, result.output
    row = CampaignStore(res / "c").read_rows().to_pylist()[0]
    assert row["status"] == "solver_failed" and "no feasible QP" in row["message"]
    # the closed loop computed the metrics up to the end: off the road, departed
    for m in ("mean_abs_lat_err_m", "max_abs_lat_err_m", "max_abs_beta_deg", "distance_m"):
        assert math.isfinite(row[m]), m
    assert row["max_abs_lat_err_m"] > 1.85 and row["departed"] is True
    table = json.loads(runner.invoke(app, ["table", str(res / "c"), "--format", "json"]).stdout)
    assert len(table) == 1 and table[0]["n_departed"] == 1
    assert table[0]["median_max_abs_lat_err_m"] == pytest.approx(row["max_abs_lat_err_m"])
    assert [(r["n_ok"], r["n_ended"], r["n_lost"], r["n_failed"]) for r in table] == [(0, 1, 0, 1)]
