"""Campaigns whose sets are decided as they run (drifteval.analysis.adaptive): an estimate's
rows carry what its weights need and the estimate follows from the store alone, a stopped
search or estimate resumes to the same rows, and a search's worst sets, exported as fixed sets,
run again to the same margins bit for bit."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from drifteval.campaign.store import CampaignStore
from tests.helpers import (
    ADAPTIVE_BASE,
    ADAPTIVE_SEARCH,
    ADAPTIVE_STAGES,
    reproducible_rows,
    run_cli,
)

ESTIMATE = ADAPTIVE_BASE + ADAPTIVE_STAGES


def spec(tmp_path: Path, text: str, name: str) -> Path:
    path = tmp_path / f"{name}.toml"
    path.write_text(text.format(name=name))
    return path


@pytest.fixture(scope="module")
def estimated(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("estimate")
    result = run_cli("run", spec(tmp, ESTIMATE, "est"), "--results", tmp / "r", "--jobs", 1)
    assert result.exit_code == 0, result.output
    return tmp / "r" / "est"


def test_an_estimate_row_stores_what_its_weight_needs(estimated):
    frame = reproducible_rows(estimated)
    assert len(frame) == 60 and set(frame.sample_stage) == {0, 1, 2}

    # the nominal density of a length uniform on [5, 40]: 1/35 wherever it was drawn
    assert np.allclose(frame.sample_log_p, -math.log(35.0))
    assert np.isfinite(frame.sample_log_q).all()
    assert frame.design_ice_patches_0_length_m.equals(frame.patch0_length_m)
    assert ((frame.patch0_length_m >= 5) & (frame.patch0_length_m <= 40)).all()


def test_the_estimate_follows_from_the_store_alone(estimated):
    result = run_cli("estimate", estimated, "--json")
    assert result.exit_code == 0, result.output
    (record,) = json.loads(result.output)
    assert {"arm", "v_ref_mps", "event", "method", "p", "ci_low", "ci_high", "runs",
            "ess"} <= set(record)
    assert record["arm"] == "esc" and record["event"] == "spun" and record["method"] == "ce"
    frame = reproducible_rows(estimated)
    estimating = frame[frame.sample_stage >= record["exploration_runs"] // 20]
    assert len(estimating) == record["estimation_runs"] > 0
    weights = np.exp(estimating.sample_log_p - estimating.sample_log_q)
    failed = estimating.margin_spun_deg < 0
    assert record["p"] == pytest.approx(float(np.mean(weights * failed)), rel=1e-12)
    assert record["ci_low"] <= record["p"] <= record["ci_high"]


def test_a_stopped_estimate_resumes_to_the_same_rows(estimated, tmp_path):
    path = spec(tmp_path, ESTIMATE, "est")
    stopped = run_cli("run", path, "--results", tmp_path / "r", "--jobs", 1, "--max-runs", 25)
    assert stopped.exit_code == 0, stopped.output
    assert len(reproducible_rows(tmp_path / "r" / "est")) < 60
    status = run_cli("status", tmp_path / "r" / "est")
    assert "PARTIAL" in status.output or "left" in status.output
    resumed = run_cli("resume", tmp_path / "r" / "est", "--jobs", 1)
    assert resumed.exit_code == 0, resumed.output
    pd.testing.assert_frame_equal(reproducible_rows(tmp_path / "r" / "est"),
                                  reproducible_rows(estimated))


@pytest.fixture
def searched(adaptive_search_folder):
    """The TPE search ``srch`` (:data:`tests.helpers.ADAPTIVE_SEARCH`), finished."""
    return adaptive_search_folder


def test_a_search_runs_its_points_as_rows_and_resumes_to_them(searched, tmp_path):
    frame = reproducible_rows(searched)
    assert len(frame) == 8 and sorted(frame.ice_set) == list(range(8))
    again = tmp_path / "again.toml"
    again.write_text(ADAPTIVE_SEARCH.format(name="srch"))
    stopped = run_cli("run", again, "--results", tmp_path / "r", "--jobs", 1, "--max-runs", 6)
    assert stopped.exit_code == 0, stopped.output
    resumed = run_cli("resume", tmp_path / "r" / "srch", "--jobs", 1)
    assert resumed.exit_code == 0, resumed.output
    pd.testing.assert_frame_equal(reproducible_rows(tmp_path / "r" / "srch"), frame)


def test_an_exported_failure_runs_again_to_the_same_margin(searched, tmp_path):
    export = tmp_path / "worst.toml"
    listed = run_cli("failures", searched, "--json", "--closest", 3, "--export", export)
    assert listed.exit_code == 0, listed.output
    worst = json.loads(listed.stdout)
    assert len(worst) >= 3 and worst == sorted(worst, key=lambda r: (r["margin"], r["run_id"]))
    rerun = run_cli("run", export, "--results", tmp_path / "r", "--jobs", 1)
    assert rerun.exit_code == 0, rerun.output
    again = reproducible_rows(tmp_path / "r" / "srch-failures").set_index("patch0_length_m")
    for run in worst:
        row = again.loc[run["parameters"]["ice.patches[0].length_m"]]
        assert row.margin_departed_m == run["margin"]  # bit for bit


@pytest.mark.slow
def test_an_estimate_killed_mid_round_resumes_to_the_same_rows(estimated, tmp_path):
    """SIGKILL of the launching process in the middle of a round: the resume decides the same
    points again from the stored rows and ends with the rows of an uninterrupted run."""
    import signal
    import subprocess
    import sys
    import time

    path = spec(tmp_path, ESTIMATE, "est")
    folder = tmp_path / "r" / "est"
    proc = subprocess.Popen([sys.executable, "-m", "drifteval.cli", "run", str(path),
                             "--results", str(tmp_path / "r"), "--jobs", "1"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 240
        while time.monotonic() < deadline and proc.poll() is None:
            if folder.is_dir() and 25 <= len(CampaignStore(folder).done_ids()) < 60:
                break  # in the second round
            time.sleep(0.05)
        assert proc.poll() is None, "the estimate finished before the kill"
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert len(CampaignStore(folder).done_ids()) < 60
    resumed = run_cli("resume", folder, "--jobs", 1)
    assert resumed.exit_code == 0, resumed.output
    pd.testing.assert_frame_equal(reproducible_rows(folder), reproducible_rows(estimated))


@pytest.mark.slow
def test_an_estimate_on_a_dask_cluster_has_the_local_rows(estimated, tmp_path, loopback_cluster):
    from drifteval._jax import cache_dir

    result = run_cli("run", spec(tmp_path, ESTIMATE, "est"), "--results", tmp_path / "r",
                     "--executor", "dask", "--scheduler", loopback_cluster.address,
                     "--jax-cache", cache_dir())
    assert result.exit_code == 0, result.output
    pd.testing.assert_frame_equal(reproducible_rows(tmp_path / "r" / "est"),
                                  reproducible_rows(estimated))


# a patch whose side is drawn per set ({ choice = [...] }): a categorical parameter
SIDED = ADAPTIVE_BASE.replace('length_m = {{ uniform = [5, 40] }} }}]',
                     'length_m = {{ uniform = [5, 40] }}, '
                     'side = {{ choice = ["left", "right"] }} }}]')


def test_a_drawn_side_is_estimated_searched_and_exported_as_a_categorical(tmp_path):
    assert SIDED != ADAPTIVE_BASE
    estimate = SIDED + ADAPTIVE_STAGES.replace("max_runs = 60", "max_runs = 40")
    result = run_cli("run", spec(tmp_path, estimate, "est"), "--results", tmp_path / "r",
                     "--jobs", 1)
    assert result.exit_code == 0, result.output
    frame = reproducible_rows(tmp_path / "r" / "est")
    assert len(frame) == 40 and set(frame.patch0_side) <= {"left", "right"}
    assert frame.design_ice_patches_0_side.equals(frame.patch0_side)  # the point's side ran
    # the nominal density: a uniform length on [5, 40] times an equal choice of two sides
    assert np.allclose(frame.sample_log_p, -math.log(35.0) - math.log(2.0))
    search = SIDED + '[search]\nmethod = "random"\nruns = 6\nbatch = 3\n'
    result = run_cli("run", spec(tmp_path, search, "srch"), "--results", tmp_path / "r",
                     "--jobs", 1)
    assert result.exit_code == 0, result.output
    searched = reproducible_rows(tmp_path / "r" / "srch")
    assert len(searched) == 6 and set(searched.patch0_side) <= {"left", "right"}
    export = tmp_path / "worst.toml"
    listed = run_cli("failures", tmp_path / "r" / "srch", "--json", "--closest", 6,
                     "--export", export)
    assert listed.exit_code == 0, listed.output
    worst = json.loads(listed.stdout)
    assert {r["parameters"]["ice.patches[0].side"] for r in worst} <= {"left", "right"}
    assert "'ice.patches[0].side' = " in export.read_text() or \
        '"ice.patches[0].side" = ' in export.read_text()
    rerun = run_cli("run", export, "--results", tmp_path / "r", "--jobs", 1)
    assert rerun.exit_code == 0, rerun.output
    again = reproducible_rows(tmp_path / "r" / "srch-failures").set_index(
        ["patch0_length_m", "patch0_side"])
    for run in worst:
        p = run["parameters"]
        row = again.loc[(p["ice.patches[0].length_m"], p["ice.patches[0].side"])]
        assert row.margin_departed_m == run["margin"]  # bit for bit


def test_a_campaign_of_points_counts_each_points_runs():
    from drifteval.campaign.spec import parse_campaign

    text = (ESTIMATE.format(name="n")
            .replace('controller = ["esc"]', 'controller = ["esc", "mpc"]')
            .replace("v_ref_mps = [25]", "v_ref_mps = [20, 25]"))
    campaign = parse_campaign(text)
    assert campaign.n_runs == campaign.sets * 4
    point = {"values": {"ice.patches[0].length_m": 10.0}, "grid_point": ""}
    points = ({**point, "v_ref_mps": 20.0, "arms": ["esc"]},
              {**point, "v_ref_mps": 25.0, "arms": ["esc", "mpc"]})
    assert campaign.with_points(points).n_runs == 3  # not 2 sets x 2 speeds x 2 arms
