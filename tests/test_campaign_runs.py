"""Campaigns end to end on tiny specs (ESC, 150-300 m; one with the MPC): resume runs
only what is missing, --extend only adds runs, --retry-failed reruns failures, a raising run is a
row, a busy folder is refused, and the metrics are bit-identical for --jobs 1, --jobs 2, another
joblib backend and a campaign killed with SIGKILL and resumed. Tables say how complete they are;
queries go through DuckDB. Ctrl-C is tests/test_ctrl_c.py's."""

import json
import os
import signal
import subprocess

import pandas as pd
import pyarrow.parquet as pq
import pytest

from drifteval.campaign.spec import load_campaign
from drifteval.campaign.store import CampaignStore
from drifteval.sim.metrics import METRIC_COLUMNS
from tests.helpers import DRIFTEVAL, rows, run_cli, wait_for_run_file, write_spec

SIMULATED_METRICS = [m for m in METRIC_COLUMNS if m != "wall_time_s"]  # all but the timing


# -- resume, extend, retry ------------------------------------------------------------------------


def test_resume_runs_only_what_is_missing(tmp_path, count_runs):
    spec = write_spec(tmp_path / "c.toml", sets=3)
    res = tmp_path / "results"
    result = run_cli("run", spec, "--results", res, "--jobs", 1, "--max-runs", 2)
    assert result.exit_code == 0, result.output
    assert len(count_runs) == 2 and "2 of 6 runs (PARTIAL)" in result.stdout
    result = run_cli("resume", res / "c", "--jobs", 1)
    assert result.exit_code == 0, result.output
    assert len(count_runs) == 6 and len(set(count_runs)) == 6  # the 4 others, none twice
    assert "6 of 6 runs (complete)" in result.stdout
    result = run_cli("run", spec, "--results", res, "--jobs", 1)
    assert result.exit_code == 0 and len(count_runs) == 6  # nothing left to run
    assert set(count_runs) == CampaignStore(res / "c").done_ids()
    manifest = json.loads((res / "c" / "manifest.json").read_text())
    assert manifest["spec_text"] == spec.read_text() and manifest["n_runs"] == 6
    assert manifest["spec_hash"] == load_campaign(spec).spec_hash()


def test_extend_accepts_added_runs_and_refuses_other_changes(tmp_path, count_runs):
    res = tmp_path / "results"
    spec = write_spec(tmp_path / "c.toml", sets=2, speeds=(20,))
    assert run_cli("run", spec, "--results", res, "--jobs", 1).exit_code == 0
    assert len(count_runs) == 2

    write_spec(spec, sets=2, speeds=(20, 25))
    result = run_cli("run", spec, "--results", res, "--jobs", 1)
    assert result.exit_code == 2 and len(count_runs) == 2
    assert "[grid].v_ref_mps: [20.0] -> [20.0, 25.0]" in result.stderr
    assert "rerun with --extend" in result.stderr
    result = run_cli("run", spec, "--results", res, "--jobs", 1, "--extend")
    assert result.exit_code == 0, result.output
    assert len(count_runs) == 4  # only the two runs at 25 m/s
    write_spec(spec, sets=3, speeds=(20, 25))
    assert run_cli("run", spec, "--results", res, "--jobs", 1, "--extend").exit_code == 0
    assert len(count_runs) == 6  # set 2 at both speeds
    manifest = json.loads((res / "c" / "manifest.json").read_text())
    assert len(manifest["history"]) == 2 and manifest["spec"]["ice"]["sets"] == 3
    assert manifest["source_hash"] and manifest["git_commit"] != ""

    spec.write_text(spec.read_text().replace('seed = 1', 'seed = 1\ndescription = "now with a note"'))
    assert run_cli("run", spec, "--results", res, "--jobs", 1, "--extend").exit_code == 0
    assert len(count_runs) == 6  # a new description adds no run

    write_spec(spec, seed=2, sets=3, speeds=(20, 25))
    result = run_cli("run", spec, "--results", res, "--jobs", 1, "--extend")
    assert result.exit_code == 2 and len(count_runs) == 6
    assert result.stderr.startswith("Error: ") and len(result.stderr.splitlines()) == 1
    assert "--extend only allows added ice sets, speeds or controllers: " in result.stderr
    assert "[campaign].seed: 1 -> 2" in result.stderr
    write_spec(spec, sets=3, speeds=(25,))
    result = run_cli("run", spec, "--results", res, "--jobs", 1, "--extend")
    assert result.exit_code == 2 and "[grid].v_ref_mps: drops [20.0]" in result.stderr


def test_a_run_that_raises_is_a_row_and_retry_failed_reruns_it(tmp_path, monkeypatch):
    import drifteval.sim.closed_loop as closed_loop

    original = closed_loop.prepare

    def flaky(scenario, controller, **kw):
        if scenario.v_ref_mps == 25.0:
            raise RuntimeError("boom")
        return original(scenario, controller, **kw)

    monkeypatch.setattr(closed_loop, "prepare", flaky)
    spec = write_spec(tmp_path / "c.toml", sets=2)
    res = tmp_path / "results"
    result = run_cli("run", spec, "--results", res, "--jobs", 1)
    assert result.exit_code == 0, result.output  # the campaign went on
    frame = rows(res / "c")
    failed = frame[frame.status != "ok"]
    assert len(frame) == 4 and len(failed) == 2 and set(failed.v_ref_mps) == {25.0}
    assert all(failed.status == "error")
    assert all(e.startswith("RuntimeError: boom (at ") for e in failed.error)
    assert frame[frame.status == "ok"].error.isna().all()
    assert failed.mean_abs_lat_err_m.isna().all()
    assert not any((res / "c" / "traces" / f"{i}.parquet").exists() for i in failed.run_id)
    table = json.loads(run_cli("table", res / "c", "--format", "json").stdout)
    assert [(r["v_ref_mps"], r["n_ok"], r["n_failed"], r["n_done"]) for r in table] == [
        (20.0, 2, 0, 2), (25.0, 0, 2, 2)]
    # raised before the runs started: no metrics, so lost (left out), not ended
    assert [(r["n_ended"], r["n_lost"]) for r in table] == [(0, 0), (0, 2)]
    assert all(r["median_max_abs_lat_err_m"] is None for r in table if r["v_ref_mps"] == 25.0)
    title = run_cli("table", res / "c").stdout.splitlines()[0]
    assert "0 ended; 2 lost runs left out (error without metrics 2)" in title
    status = run_cli("status", res / "c").stdout
    assert "4 of 4 runs done (ok 2, error 2), 0 left" in status

    monkeypatch.setattr(closed_loop, "prepare", original)
    assert run_cli("run", spec, "--results", res, "--jobs", 1).exit_code == 0
    assert (rows(res / "c").status != "ok").sum() == 2  # plain resume keeps failures
    result = run_cli("run", spec, "--results", res, "--jobs", 1, "--retry-failed")
    assert result.exit_code == 0, result.output
    assert "4 runs, 4 done (2 failed, to retry), 2 to run" in result.stderr
    again = rows(res / "c")
    assert (again.status == "ok").all()
    unchanged = again[~again.run_id.isin(failed.run_id)]
    assert unchanged.started_at.tolist() == frame[frame.status == "ok"].started_at.tolist()


def test_a_busy_folder_is_refused(tmp_path):
    spec = write_spec(tmp_path / "c.toml", sets=1)
    res = tmp_path / "results"
    holder = CampaignStore(res / "c")
    holder.acquire_lock()
    try:
        result = run_cli("run", spec, "--results", res, "--jobs", 1)
    finally:
        holder.release_lock()
    assert result.exit_code == 1
    assert result.stderr.startswith(f"Error: {res / 'c'} is in use by pid {os.getpid()} on ")
    assert not (res / "c" / "runs").exists() and not (res / "c" / "manifest.json").exists()


# -- bit-identical metrics: --jobs 1, --jobs 2, killed and resumed --------------------------------


@pytest.mark.slow
def test_metrics_are_bit_identical_for_jobs_1_jobs_2_and_kill_and_resume(tmp_path):
    # 150 m: both patches (40-55 m, 90-105 m) and the recovery after them
    spec = write_spec(tmp_path / "c.toml", sets=3, speeds=(20, 25), controllers=("mpc", "esc"))
    one, two, killed = tmp_path / "one", tmp_path / "two", tmp_path / "killed"
    result = run_cli("run", spec, "--results", one, "--jobs", 1)
    assert result.exit_code == 0, result.output
    result = run_cli("run", spec, "--results", two, "--jobs", 2)
    assert result.exit_code == 0, result.output

    proc = subprocess.Popen([*DRIFTEVAL, "run", str(spec), "--results", str(killed),
                             "--jobs", "2"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    wait_for_run_file(killed / "c", proc)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    n_before = len(CampaignStore(killed / "c").done_ids())
    assert (killed / "c" / "lock").exists()  # left behind by the killed process
    # --allow-code-change: the sources may be edited between the two processes (not under test)
    resumed = subprocess.run([*DRIFTEVAL, "resume", str(killed / "c"), "--jobs", "2",
                              "--allow-code-change"], capture_output=True, text=True, timeout=600)
    assert resumed.returncode == 0, resumed.stderr
    assert "took over a stale lock of pid" in resumed.stderr
    assert 1 <= n_before < 12, "the kill came too late to test a resume"

    columns = ["run_id", "controller", "v_ref_mps", "ice_set", "patch0_length_m",
               "patch1_length_m", *SIMULATED_METRICS]
    frames = [rows(folder / "c") for folder in (one, two, killed)]
    assert all(len(f) == 12 and (f.status == "ok").all() for f in frames)
    reference = frames[0][columns]
    for frame in frames[1:]:
        pd.testing.assert_frame_equal(frame[columns], reference, check_exact=True)

    # the MPC ran in the workers with its own summary columns; each worker had its own core
    mpc = frames[1][frames[1].controller == "mpc"]
    assert len(mpc) == 6 and mpc.mpc_solve_ms_median.notna().all()
    pinned = frames[1][~frames[1].worker_core_shared.astype(bool)]
    cores = pinned.groupby("worker_pid").worker_core.agg(set)
    assert all(len(c) == 1 for c in cores) and len(set.union(set(), *cores)) == len(cores)
    assert frames[0].worker_core.notna().all()  # --jobs 1: this process, pinned for the pool


def test_another_joblib_backend_gives_the_rows_of_the_local_pool(tmp_path):
    """``joblib.parallel_config(backend=...)`` other than loky and dask (here threading): the
    same tasks through one ``joblib.Parallel``, the same metrics."""
    import joblib

    from drifteval.campaign.launch import launch

    campaign = load_campaign(write_spec(tmp_path / "c.toml", sets=2))
    with joblib.parallel_config(backend="threading", n_jobs=2):
        report = launch(campaign, tmp_path / "threads", jobs=2, log=lambda _: None)
    assert report.n_ran == 4 and report.n_failed == 0 and not report.interrupted
    launch(campaign, tmp_path / "here", jobs=1, log=lambda _: None)
    columns = ["run_id", *SIMULATED_METRICS]
    got, want = rows(tmp_path / "threads" / "c"), rows(tmp_path / "here" / "c")
    pd.testing.assert_frame_equal(got[columns], want[columns], check_exact=True)


def test_kept_workers_serve_the_next_pool_and_exit_after(tmp_path):
    """An adaptive campaign's rounds are one launch each: within keep_workers the second
    launch's runs are run by the first launch's worker processes (their compiled programs
    kept), and the workers have exited once the block ends."""
    from drifteval.campaign.launch import launch
    from drifteval.campaign.pool import local

    spec = load_campaign(write_spec(tmp_path / "c.toml", sets=2, speeds=(15,), distance_m=300))
    wider = load_campaign(write_spec(tmp_path / "c.toml", sets=2, speeds=(15, 20),
                                     distance_m=300))
    with local.keep_workers():
        launch(spec, tmp_path / "r", jobs=2, log=lambda _: None)
        kept = [w.process for w in local._KEPT]
        assert kept and all(p.is_alive() for p in kept)
        launch(wider, tmp_path / "r", jobs=2, extend=True, log=lambda _: None)
    frame = rows(tmp_path / "r" / "c")
    assert set(frame.worker_pid[frame.v_ref_mps == 20.0]) <= {p.pid for p in kept}
    assert not local._KEPT and not any(p.is_alive() for p in kept)


# -- tables, status, queries ----------------------------------------------------------------------


@pytest.fixture(scope="module")
def partial(tmp_path_factory):
    """A tiny ESC campaign with 5 of its 8 runs done (2 workers)."""
    tmp = tmp_path_factory.mktemp("partial")
    spec = write_spec(tmp / "c.toml", sets=4, speeds=(15, 25), distance_m=300)
    result = run_cli("run", spec, "--results", tmp / "results", "--jobs", 2, "--max-runs", 5)
    assert result.exit_code == 0, result.output
    return tmp / "results" / "c"


def test_table_counts_and_completeness_of_a_partial_campaign(partial):
    frame = rows(partial)
    assert len(frame) == 5
    table = pd.DataFrame(json.loads(run_cli("table", partial, "--format", "json").stdout))
    assert list(table.v_ref_mps) == [15.0, 25.0] and list(table.controller) == ["esc", "esc"]
    assert list(table.n_expected) == [4, 4] and table.n_done.sum() == 5
    for rec in table.itertuples():
        sel = frame[frame.v_ref_mps == rec.v_ref_mps]
        assert rec.n_done == len(sel)
        assert rec.median_max_abs_lat_err_m == pytest.approx(sel.max_abs_lat_err_m.median())
        assert rec.median_mean_abs_lat_err_m == pytest.approx(sel.mean_abs_lat_err_m.median())
        assert rec.n_beta_over_10deg == (sel.max_abs_beta_deg > 10).sum()
        assert rec.n_departed == sel.departed.sum()
    text = run_cli("table", partial).stdout
    assert "5 of 8 runs (PARTIAL)" in text.splitlines()[0]
    written = pq.read_table(partial / "tables" / "summary.parquet").to_pandas()
    # the files hold the counts; `table` adds their exact intervals after them
    assert list(table.columns[: len(written.columns)]) == list(written.columns)
    pd.testing.assert_frame_equal(written, table[written.columns], check_dtype=False)


def test_table_formats(partial):
    md = run_cli("table", partial, "--format", "md").stdout.splitlines()
    assert md[0].startswith("**c: Table I, 5 of 8 runs") and md[2].startswith("| v_ref_mps |")
    assert set(md[3]) <= set("|-: ") and len(md) == 6
    csv = run_cli("table", partial, "--format", "csv").stdout
    assert list(pd.read_csv(__import__("io").StringIO(csv)).columns[:3]) == ["v_ref_mps", "arm",
                                                                            "controller"]
    assert (partial / "tables" / "summary.md").read_text().startswith("**c: Table I")
    bad = run_cli("table", partial, "--format", "xml")
    assert bad.exit_code == 2 and bad.stderr.startswith("Error: --format must be one of text, md")


def test_status_says_what_is_left(partial):
    out = run_cli("status", partial).stdout
    assert out.startswith("c: 5 of 8 runs done (ok 5), 3 left; not running")
    assert f"resume with: drifteval resume {partial}" in out


def test_query_runs_and_traces_with_duckdb(partial):
    sql = ("SELECT controller, count(*) AS n, median(max_abs_lat_err_m) AS m FROM runs "
           "WHERE v_ref_mps = 25 GROUP BY controller")
    result = run_cli("query", partial, sql, "--format", "json")
    assert result.exit_code == 0, result.output
    got = json.loads(result.stdout)
    frame = rows(partial)
    sel = frame[frame.v_ref_mps == 25]
    assert got == [{"controller": "esc", "n": len(sel),
                    "m": pytest.approx(sel.max_abs_lat_err_m.median())}]
    csv = run_cli("query", partial, "SELECT run_id FROM runs ORDER BY run_id", "--format", "csv")
    assert csv.stdout.split() == ["run_id", *sorted(frame.run_id)]
    traces = json.loads(run_cli("query", partial, "SELECT run_id, count(*) AS n, "
                                "max(t_s) AS t FROM traces GROUP BY run_id", "--format",
                                "json").stdout)
    assert {t["run_id"] for t in traces} == set(frame.run_id)
    bad = run_cli("query", partial, "SELECT nope FROM runs")
    assert bad.exit_code == 2 and bad.stderr.startswith("Error: SQL ")


def test_traces_are_10_hz_and_carry_the_run_scenario(partial):
    from drifteval.sim.closed_loop import read_trace

    frame = rows(partial)
    run = frame.iloc[0]
    trace, scenario = read_trace(partial / "traces" / f"{run.run_id}.parquet")
    assert trace.t_s.diff().dropna().iloc[:-1].round(9).eq(0.1).all()
    assert [p.length_m for p in scenario.patches] == [run.patch0_length_m, run.patch1_length_m]


def test_demo_runs_a_campaign_and_prints_its_table(tmp_path):
    spec = write_spec(tmp_path / "c.toml", sets=1, speeds=(20,))
    result = run_cli("demo", "--spec", spec, "--results", tmp_path / "r", "--jobs", 1)
    assert result.exit_code == 0, result.output
    assert "c: Table I, 1 of 1 runs (complete)" in result.stdout
    assert "median_max_abs_lat_err_m" in result.stdout
