"""A campaign with grid axes ([loop] latency_s = [...]) gets Table I and the paired tests per
grid point: synthetic rows written into a folder (no simulation)."""

import numpy as np
import pytest
from typer.testing import CliRunner

from drifteval.analysis import grid
from drifteval.analysis.stats import load_runs
from drifteval.campaign.aggregate import summary_table
from drifteval.campaign.expand import expand, grid_labels
from drifteval.campaign.launch import load_folder_campaign
from drifteval.campaign.spec import parse_campaign
from drifteval.campaign.store import CampaignStore
from drifteval.cli import app
from tests.helpers import blank_metrics, write_folder

SPEC = """
[campaign]
name = "grid"
seed = 5
[scenario]
kind = "s2"
[ice]
sets = 8
patches = [ { axle = "rear", start_m = 415, length_m = { uniform = [5, 15] } } ]
[grid]
controller = ["mpc", "esc"]
v_ref_mps = [25]
[loop]
latency_s = [0, 0.02]
[loop.noise]
e_m = 0.03
"""


def metrics(spec):
    """mpc: 0.5 m at no latency, 8 m and solver_failed at 20 ms; esc: 1 m, then 1.5 m."""
    latency = spec.scenario.loop.latency_s
    row = dict(blank_metrics())
    if spec.arm == "mpc":
        err = 0.5 + 0.01 * spec.ice_set if latency == 0 else 8.0 + 0.01 * spec.ice_set
        if latency:
            row.update(status="solver_failed", message="failed", error="failed")
    else:
        err = (1.0 if latency == 0 else 1.5) + 0.02 * spec.ice_set
    row.update(max_abs_lat_err_m=err, mean_abs_lat_err_m=err / 10, max_abs_beta_deg=5.0,
               departed=bool(err > 1.85))
    return row


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    return write_folder(tmp_path_factory.mktemp("results") / "grid", SPEC, metrics)[0]


def test_runs_carry_their_grid_point_and_the_labels_are_in_expansion_order():
    campaign = parse_campaign(SPEC)
    assert grid_labels(campaign) == ["loop.latency_s=0", "loop.latency_s=0.02"]
    points = {(r.arm, r.ice_set, r.grid_point) for r in expand(campaign)}
    assert len(points) == 2 * 8 * 2
    plain = parse_campaign(SPEC.split("[loop]")[0])
    assert {r.grid_point for r in expand(plain)} == {""}


def test_the_summary_has_a_row_per_grid_point_and_a_campaign_without_axes_none(folder):
    t1 = summary_table(load_folder_campaign(folder), CampaignStore(folder))
    assert list(t1.columns[:3]) == ["v_ref_mps", "arm", "grid_point"]
    assert list(t1.grid_point) == ["loop.latency_s=0"] * 2 + ["loop.latency_s=0.02"] * 2
    row = t1.set_index(["grid_point", "arm"]).loc[("loop.latency_s=0.02", "mpc")]
    assert row.n_expected == 8 and row.n_ended == 8 and row.n_departed == 8
    assert row.median_max_abs_lat_err_m == pytest.approx(8.035)
    assert "grid_point" not in summary_table(
        parse_campaign(SPEC.split("[loop]")[0]), CampaignStore(folder.parent / "none"))


def test_paired_tests_pair_within_each_grid_point(folder):
    campaign = load_folder_campaign(folder)
    result = grid.study(campaign, CampaignStore(folder), load_runs(folder))
    paired = result["paired"].set_index(["grid_point", "metric"])
    at0 = paired.loc[("loop.latency_s=0", "max_abs_lat_err_m")]
    at20 = paired.loc[("loop.latency_s=0.02", "max_abs_lat_err_m")]
    assert at0.n_pairs == at20.n_pairs == 8 and at20.n_arm_ended == 8
    assert at0.median_diff == pytest.approx(-0.5 - 0.01 * 3.5, abs=0.02) and at0.n_arm_lower == 8
    assert at20.median_diff == pytest.approx(6.5 - 0.01 * 3.5, abs=0.05) and at20.n_arm_lower == 0
    assert np.all(result["paired"].p_holm >= result["paired"].p_value)


def test_analyze_grid_prints_both_tables_and_draws_the_figure(folder, tmp_path):
    out = tmp_path / "grid.png"
    res = CliRunner().invoke(app, ["analyze", "grid", str(folder), "--plot", str(out)])
    assert res.exit_code == 0, res.output
    assert "loop.latency_s=0.02" in res.output and "paired against esc" in res.output
    assert out.stat().st_size > 10_000
    bad = CliRunner().invoke(app, ["analyze", "grid", str(folder), "--axis", "vehicle.m"])
    assert bad.exit_code == 2 and "not a grid axis" in bad.output
