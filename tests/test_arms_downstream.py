"""Statistics, figures and the report for any number of arms, on synthetic run rows (no
simulation): every arm is tested against the baseline at every speed with Holm-corrected
p-values, counts carry exact binomial intervals, S3 units are paired by the oncoming car's grid
point, stores without an ``arm`` column still work, and the page escapes what it shows."""

import hashlib
import json
import math
import re

import numpy as np
import pandas as pd
import pytest

from drifteval.analysis import stats
from drifteval.campaign.expand import expand
from drifteval.campaign.runner import config_columns
from drifteval.campaign.spec import parse_campaign
from drifteval.campaign.store import metric_fields
from drifteval.pages import report
from drifteval.plots import campaign as cplots
from tests.helpers import page_section

THREE_ARMS = """
[campaign]
name = "three"
seed = 5
description = "three arms, synthetic rows"

[scenario]
kind = "s2"

[ice]
sets = 12
patches = [
  { axle = "front", start_m = 147, length_m = { uniform = [5, 15] } },
  { axle = "rear",  start_m = 415, length_m = { uniform = [5, 15] } },
]

[arms.esc-soft]
controller = "esc"
options = { yaw_threshold_radps = 0.2 }

[grid]
controller = ["mpc", "esc-soft", "esc"]
v_ref_mps = [15, 25]
"""
S3_SPEC = """
[campaign]
name = "s3syn"
seed = 3

[scenario]
kind = "s3"

[ice]
sets = 4

[other]
ice_s_m = [480, 500, 520]

[grid]
controller = ["mpc", "esc"]
v_ref_mps = [25]
"""
FAILED = {(25.0, 10): "timeout", (25.0, 11): "worker_died"}  # esc-soft runs that did not finish


def blank_metrics():
    """Every metric column a run file must hold, unset; then status ok."""
    row = {name: (False if str(kind) == "bool" else math.nan) for name, kind in metric_fields()}
    return {**row, "status": "ok", "error": None, "message": "reached the end"}


def write_folder(folder, spec_text, campaign_dict, rows):
    (folder / "runs").mkdir(parents=True)
    manifest = {"format": 1, "campaign": folder.name, "spec_source": f"{folder.name}.toml",
                "spec_text": spec_text, "spec": campaign_dict, "spec_hash": "feedbeef",
                "drifteval_version": "0.1.0", "git_commit": "abc123",
                "created_at": "2025-01-01T00:00:00+00:00", "history": []}
    (folder / "manifest.json").write_text(json.dumps(manifest))
    for row in rows:
        pd.DataFrame([row]).to_parquet(folder / "runs" / f"{row['run_id']}.parquet", index=False)
    return folder


def three_arm_metrics(spec):
    """mpc has half the baseline's errors; esc-soft the baseline's within +-1%; two esc-soft
    runs at 25 m/s failed (FAILED)."""
    k = (spec.ice_set + 1) * spec.v_ref_mps / 15.0
    factor = {"mpc": 0.5, "esc-soft": 1.0 + 0.01 * (-1) ** spec.ice_set, "esc": 1.0}[spec.arm]
    out = {**blank_metrics(), "mean_abs_lat_err_m": 0.01 * k * factor,
           "max_abs_lat_err_m": 0.3 * k * factor, "max_abs_beta_deg": 4.0 + 2.0 * spec.ice_set}
    out["departed"] = out["max_abs_lat_err_m"] > 1.85
    status = FAILED.get((spec.v_ref_mps, spec.ice_set)) if spec.arm == "esc-soft" else None
    if status:
        out.update({k: math.nan for k in ("mean_abs_lat_err_m", "max_abs_lat_err_m",
                                          "max_abs_beta_deg")}, status=status,
                   message=f"run ended: {status}")
    return out


@pytest.fixture(scope="module")
def three(tmp_path_factory):
    campaign = parse_campaign(THREE_ARMS, source="three.toml")
    rows = [{**config_columns(s), **three_arm_metrics(s)} for s in expand(campaign)]
    folder = write_folder(tmp_path_factory.mktemp("results") / "three", THREE_ARMS,
                          campaign.to_dict(), rows)
    return {"folder": folder, "runs": stats.load_runs(folder), "spec": campaign.to_dict()}


# -- statistics ----------------------------------------------------------------------------------


def test_holm_matches_a_hand_computed_example():
    # sorted 0.005, 0.01, 0.03, 0.04 times m - i = 4, 3, 2, 1: 0.02, 0.03, 0.06, 0.04, and the
    # running maximum lifts the last to 0.06; the untested NaN stays out of m
    p = [0.01, 0.04, 0.03, 0.005, math.nan]
    adjusted = stats.holm(p)
    np.testing.assert_allclose(adjusted[:4], [0.03, 0.06, 0.06, 0.02])
    assert math.isnan(adjusted[4])
    assert np.all(adjusted[:4] >= np.asarray(p[:4]))
    assert stats.holm([0.5, 0.6]).tolist() == [1.0, 1.0]  # clipped at 1


def test_every_arm_is_tested_against_the_baseline_at_every_speed(three):
    runs = three["runs"]
    arms = stats.arm_order(three["spec"], runs)
    assert arms == ["mpc", "esc-soft", "esc"]  # grid order, not sorted
    baseline = stats.baseline_arm(three["spec"], arms)
    pt = stats.paired_tests(runs, baseline, arms=arms)
    assert baseline == "esc" and set(pt["baseline"]) == {"esc"}
    assert set(zip(pt.v_ref_mps, pt.arm, pt.metric)) == {
        (v, a, m) for v in (15.0, 25.0) for a in ("mpc", "esc-soft") for m in stats.PAIRED_METRICS}
    # mpc: half the error on all 12 ice sets; exact p = 2 / 2^12, clear after the correction
    mpc = pt[pt.arm == "mpc"]
    assert (mpc.n_arm_lower == mpc.n_pairs).all() and mpc["reject_holm_0.05"].all()
    assert (mpc.median_diff < 0).all()
    # esc-soft: the two failed runs at 25 m/s leave 10 pairs there; +-1% is no difference
    soft = pt[pt.arm == "esc-soft"].set_index(["v_ref_mps", "metric"])
    assert soft.loc[(25.0, "max_abs_lat_err_m"), "n_pairs"] == 10
    assert not soft["reject_holm_0.05"].any()
    # Holm over the whole table, against an independent loop over the sorted p-values
    p = pt.p_value.to_numpy()
    order = np.argsort(p)
    m, expected, running = len(p), np.empty(len(p)), 0.0
    for i, j in enumerate(order):
        running = max(running, (m - i) * p[j])
        expected[j] = min(1.0, running)
    np.testing.assert_allclose(pt.p_holm, expected)
    assert (pt.p_holm >= pt.p_value).all()


def test_baseline_and_arm_order_resolution():
    spec = {"grid": {"controller": ["mylk", "mpc-nodrift", "mpc"]}}
    assert stats.baseline_arm(spec, stats.arm_order(spec)) == "mpc"  # no esc: the last arm
    assert stats.baseline_arm(None, ["esc", "mpc"]) == "esc"
    named = {"spec": {**spec, "report": {"baseline": "mpc-nodrift"}}}  # a whole manifest
    assert stats.baseline_arm(named, stats.arm_order(named)) == "mpc-nodrift"
    with pytest.raises(ValueError, match=r"\[report\].baseline must be one of the arms"):
        stats.baseline_arm({"report": {"baseline": "esc"}}, ["mpc", "mylk"])
    runs = pd.DataFrame({"arm": ["zz", "mpc", "aa"], "controller": "x"})
    assert stats.arm_order(spec, runs) == ["mylk", "mpc-nodrift", "mpc", "aa", "zz"]


def test_count_ci_is_the_exact_binomial_interval_and_holds_the_count():
    lo, hi = stats.count_ci(3, 10)  # Clopper-Pearson 3/10: [0.0667, 0.6525]
    assert lo == pytest.approx(0.667, abs=1e-3) and hi == pytest.approx(6.525, abs=1e-3)
    assert stats.count_ci(0, 10) == (0.0, pytest.approx(10 * (1 - 0.025 ** 0.1)))
    for k, n in ((0, 4), (1, 7), (7, 7), (30, 100)):
        lo, hi = stats.count_ci(k, n)
        assert 0.0 <= lo <= k <= hi <= n
    assert all(math.isnan(x) for x in stats.count_ci(0, 0))
    with pytest.raises(ValueError, match=r"count must be in \[0, n\]"):
        stats.count_ci(5, 4)
    table = stats.with_exact_intervals(pd.DataFrame({"n_departed": [0, 2],
                                                     "n_beta_over_10deg": [5, 1], "n_ok": [5, 8]}))
    for col in ("n_departed", "n_beta_over_10deg"):
        p, lo, hi = stats.proportion_columns(col)
        assert (table[lo] <= table[col] / table.n_ok).all()
        assert (table[col] / table.n_ok <= table[hi]).all()


def test_rows_without_an_arm_column_use_the_controller():
    rng = np.random.default_rng(2)
    esc = pd.DataFrame({"controller": "esc", "ice_set": range(9), "v_ref_mps": 20.0,
                        "status": "ok", "max_abs_lat_err_m": rng.uniform(0.5, 2.0, 9),
                        "mean_abs_lat_err_m": rng.uniform(0.1, 0.3, 9),
                        "max_abs_beta_deg": 5.0})
    mpc = esc.assign(controller="mpc", max_abs_lat_err_m=esc.max_abs_lat_err_m / 2)
    old = pd.concat([esc, mpc])
    assert "arm" not in old
    pt = stats.paired_tests(old)
    assert pt.arm.tolist() == ["mpc", "mpc"] and (pt.baseline == "esc").all()
    assert pt.set_index("metric").loc["max_abs_lat_err_m", "n_arm_lower"] == 9
    assert set(stats.median_ci_table(old).arm) == {"esc", "mpc"}
    # a folder with rows with and without an arm column: a row without one has its controller's arm
    mixed = pd.concat([old, esc.assign(arm="esc-soft")])
    assert set(stats.with_arm(mixed).arm) == {"esc", "mpc", "esc-soft"}


def test_s3_units_are_paired_by_ice_set_and_grid_point():
    campaign = parse_campaign(S3_SPEC, source="s3syn.toml")
    rows = [{**config_columns(s), **s3_metrics(s)} for s in expand(campaign)]
    pt = stats.paired_tests(pd.DataFrame(rows), metrics=stats.S3_PAIRED_METRICS)
    # 4 ice sets x 3 places of the oncoming car's ice: 12 units, not 4
    assert (pt.n_pairs == 12).all() and (pt.arm == "mpc").all()
    clearance = pt.set_index("metric").loc["min_clearance_m"]
    assert clearance.n_arm_lower == 0 and clearance.median_diff == pytest.approx(0.5)


def s3_metrics(spec):
    """esc's clearance shrinks toward the middle grid point (a collision on set 0 there), mpc
    keeps 0.5 m more; mpc leaves the road by 0.1 m per set."""
    base = 0.2 * spec.ice_set + abs(spec.scenario.other.ice_s_m - 500.0) / 20.0
    clearance = base + (0.5 if spec.arm == "mpc" else 0.0)
    return {**blank_metrics(), "min_clearance_m": clearance, "collided": clearance == 0.0,
            "max_off_road_m": 0.1 * spec.ice_set if spec.arm == "mpc" else 0.0,
            "max_abs_beta_deg": 30.0 if spec.arm == "mpc" else 3.0,
            "max_abs_lat_err_m": 1.0, "mean_abs_lat_err_m": 0.1}


# -- figures -------------------------------------------------------------------------------------


def test_arm_colours_keep_the_paper_colours_and_differ():
    arms = ["mylk", "mpc", "esc", "mpc-nodrift"]
    colours = cplots.arm_colours(arms)
    assert colours["mpc"] == "#1f77b4" and colours["esc"] == "#ff7f0e"
    assert len(set(colours.values())) == len(arms)
    assert cplots.arm_colours(arms) == colours
    assert cplots.arm_colours(["a", "b"]) == {"a": "#1f77b4", "b": "#ff7f0e"}  # tab10 in order


def test_one_paired_figure_per_arm_against_the_baseline(three, tmp_path):
    paths = cplots.write_campaign_figures(three["runs"], tmp_path, ("png",), spec=three["spec"])
    names = {p.stem for p in paths}
    assert {n for n in names if n.startswith("paired_")} == {
        "paired_max_lat_err_mpc_vs_esc", "paired_max_lat_err_esc-soft_vs_esc"}
    assert {"boxes_15mps", "boxes_25mps", "boxes_by_speed", "max_lat_err_vs_rear_patch"} <= names


# -- the report ----------------------------------------------------------------------------------


def test_three_arm_report_shows_every_arm_the_holm_family_and_the_failures(three, tmp_path):
    out = report.build_report(three["folder"], tmp_path / "r.html", n_outliers=3,
                              trace_figures=False)
    page = out.read_text(encoding="utf-8")
    arms = ("mpc", "esc-soft", "esc")
    table = page_section(page, "Table I")
    for arm in arms:
        assert re.search(rf'<span class="arm"[^>]*>{arm}</span>', table)
    assert table.count("<tr") == 1 + 2 * 3  # header, speed x arm
    # every count with its share and the share's exact binomial interval out of the ok runs
    t1 = stats.table_one(three["folder"])
    assert set(t1.n_ok) == {12, 10}
    for r in t1.itertuples():
        for k in (r.n_departed, r.n_beta_over_10deg):
            share, lo, hi = (report._percent(x) for x in stats.proportion_ci(k, r.n_ok))
            assert f'{k} <span class="ci">{share} [{lo}, {hi}]</span>' in table
    paired = page_section(page, "Paired tests")
    pt = stats.paired_tests(three["runs"], "esc", arms=list(arms))
    n = int(pt.p_value.notna().sum())
    assert n == 8 and f"Holm–Bonferroni correction was applied across the family of {n} tests" \
        in paired
    for arm in ("mpc", "esc-soft"):
        assert len(re.findall(rf'<span class="arm"[^>]*>{arm}</span>', paired)) == 4
    assert "against esc" in paired
    for p in pt.p_holm:
        assert report._p(p) in paired  # the Holm-adjusted p of every test, as printed
    assert page_section(page, "Arms").count("baseline</span>") == 1
    failed = page_section(page, "Failed runs")
    assert "timeout" in failed and "worker_died" in failed and "run ended: timeout" in failed


def test_s3_report_has_the_collision_table(tmp_path):
    campaign = parse_campaign(S3_SPEC, source="s3syn.toml")
    rows = [{**config_columns(s), **s3_metrics(s)} for s in expand(campaign)]
    folder = write_folder(tmp_path / "s3syn", S3_SPEC, campaign.to_dict(), rows)
    page = report.build_report(folder, tmp_path / "s3.html", trace_figures=False).read_text()
    table = page_section(page, "S3: collisions")
    for column in ("N<sub>collided</sub>", "median min clearance [m]", "median max off road [m]",
                   "N<sub>|β|max &gt; 10°</sub>"):
        assert column in table
    assert "<h2>Table I" not in page
    assert "0 of 12" in page_section(page, "Paired tests")  # mpc's clearance is never lower
    assert "smallest min clearance" in page
    assert "<h2>Outliers" in page and "ice_s_m 500" in page_section(page, "Outliers")


def test_report_escapes_what_it_shows(tmp_path, monkeypatch):
    """An arm name is data: ``<b>x</b>`` must show as text, never as markup."""
    arms = ["<b>x</b>", "esc"]
    rows = []
    for arm in arms:
        for i in range(6):
            run_id = hashlib.sha256(f"{arm}{i}".encode()).hexdigest()[:16]
            rows.append({**blank_metrics(), "run_id": run_id, "campaign": "esc", "seed": 1,
                         "scenario": "s2", "arm": arm, "controller": "pkg.mod:factory",
                         "v_ref_mps": 20.0, "ice_set": i, "mean_abs_lat_err_m": 0.1 + i,
                         "max_abs_lat_err_m": 1.0 + i + (arm == "esc"), "departed": False,
                         "max_abs_beta_deg": 3.0})
    spec = {"campaign": {"description": "<script>alert(1)</script>"},
            "scenario": {"kind": "s2"}, "grid": {"controller": arms, "v_ref_mps": [20.0]}}
    folder = write_folder(tmp_path / "esc", "name = '<i>'", spec, rows)

    def table_one(folder):  # the campaign layer's Table I of these rows (no spec to parse)
        ok = stats.load_runs(folder)
        return pd.DataFrame([{"v_ref_mps": 20.0, "arm": a, "controller": "pkg.mod:factory",
                              "median_mean_abs_lat_err_m": g.mean_abs_lat_err_m.median(),
                              "median_max_abs_lat_err_m": g.max_abs_lat_err_m.median(),
                              "n_beta_over_10deg": 0, "n_departed": 0, "n_ok": len(g),
                              "n_failed": 0, "n_done": len(g), "n_expected": len(g)}
                             for a, g in ok.groupby("arm", sort=False)])

    monkeypatch.setattr(stats, "table_one", table_one)
    page = report.build_report(folder, tmp_path / "e.html", trace_figures=False).read_text()
    assert "<b>x</b>" not in page and "&lt;b&gt;x&lt;/b&gt;" in page
    assert "<script>" not in page and "&lt;script&gt;" in page
    assert "&lt;i&gt;" in page  # the spec text
    assert "&lt;b&gt;x&lt;/b&gt;" in page_section(page, "Paired tests")
