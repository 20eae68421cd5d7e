"""Faults a campaign must survive, one test each: a worker killed mid-run, a run that
hangs, a damaged run file, other code on resume, a query that tries to write or read outside the
folder, a full disk, an unusable folder or manifest, and the launcher killed ten times. Runs are
ESC on 150 m (about a second each); the test controllers are in tests/fault_plugins.py."""

import errno
import json
import os
import random
import signal
import subprocess
import time
from pathlib import Path

import pandas as pd
import pytest

from drifteval.campaign import provenance
from drifteval.campaign.store import CampaignStore
from tests.fault_plugins import DIE_ONCE_MARKER
from tests.helpers import DRIFTEVAL, one_error_line, rows, run_cli, write_spec

# What a row computed (not where, when or by which process it ran).
PROVENANCE_COLUMNS = ["host", "worker_pid", "worker_core", "worker_core_shared", "started_at",
                      "wall_time_s", "batch_size", "batch_id"]
# where the code came from: equal in CI, but not while engineers edit the tree under a test
CODE_COLUMNS = ["source_hash", "git_commit", "drifteval_commit"]


def computed(frame: pd.DataFrame) -> pd.DataFrame:
    return frame.drop(columns=[c for c in PROVENANCE_COLUMNS if c in frame]).reset_index(drop=True)


def snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file()}


@pytest.fixture
def plugins(register_controller):
    register_controller("sleepy", "tests.fault_plugins:make_sleepy")
    register_controller("esc_die_once", "tests.fault_plugins:make_esc_die_once")


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """An uninterrupted campaign of 4 ESC runs (--jobs 1): the rows every fault must end in."""
    tmp = tmp_path_factory.mktemp("reference")
    spec = write_spec(tmp / "c.toml", sets=2)
    result = run_cli("run", spec, "--results", tmp / "r", "--jobs", 1)
    assert result.exit_code == 0, result.output
    return spec, tmp / "r" / "c"


# -- 1. a worker killed mid-run ------------------------------------------------------------------


def test_a_killed_worker_is_a_failed_run_and_retry_failed_reruns_it(tmp_path, plugins,
                                                                   monkeypatch):
    spec = write_spec(tmp_path / "c.toml", sets=3, controllers=("esc_die_once",))  # 6 runs
    marker = tmp_path / "died"
    monkeypatch.setenv(DIE_ONCE_MARKER, str(marker))
    res = tmp_path / "r"
    result = run_cli("run", spec, "--results", res, "--jobs", 2)
    assert result.exit_code == 0, result.output  # the campaign went on
    frame = rows(res / "c")
    died = frame[frame.status != "ok"]
    assert len(frame) == 6 and len(died) == 1 and (died.status == "worker_died").all()
    pid = int(marker.read_text())
    assert died.worker_pid.tolist() == [pid]
    assert f"(pid {pid}) was killed by SIGKILL (9)" in died.message.iloc[0]
    assert "worker_died" in result.stderr and "5 of 6" not in result.stdout
    table = json.loads(run_cli("table", res / "c", "--format", "json").stdout)
    assert sum(r["n_failed"] for r in table) == 1 and sum(r["n_done"] for r in table) == 6

    result = run_cli("run", spec, "--results", res, "--jobs", 2, "--retry-failed")
    assert result.exit_code == 0, result.output
    assert "6 runs, 6 done (1 failed, to retry), 1 to run" in result.stderr
    # the same campaign without the kill (the marker is taken: nobody dies)
    clean = run_cli("run", spec, "--results", tmp_path / "clean", "--jobs", 1)
    assert clean.exit_code == 0, clean.output
    assert run_cli("table", res / "c", "--format", "json").stdout == \
        run_cli("table", tmp_path / "clean" / "c", "--format", "json").stdout
    pd.testing.assert_frame_equal(computed(rows(res / "c")),
                                  computed(rows(tmp_path / "clean" / "c")), check_exact=True)


# -- 2. a hanging run ----------------------------------------------------------------------------


@pytest.mark.parametrize("jobs", [2, 1])
def test_a_hanging_run_ends_as_timeout_and_the_others_go_on(tmp_path, plugins, jobs):
    spec = write_spec(tmp_path / "c.toml", sets=1, speeds=(20,), controllers=("sleepy", "esc"))
    t0 = time.monotonic()
    result = run_cli("run", spec, "--results", tmp_path / "r", "--jobs", jobs,
                     "--run-timeout", 12)  # ESC: ~1 s a run; slack for a loaded machine
    assert result.exit_code == 0, result.output
    assert time.monotonic() - t0 < 90
    frame = rows(tmp_path / "r" / "c").set_index("controller")
    assert frame.loc["esc", "status"] == "ok"
    assert frame.loc["sleepy", "status"] == "timeout"
    assert "no result within the 12 s limit" in frame.loc["sleepy", "message"]
    assert 12.0 <= frame.loc["sleepy", "wall_time_s"] < 40.0
    if jobs > 1:
        assert "was killed" in frame.loc["sleepy", "message"]
    status = run_cli("status", tmp_path / "r" / "c").stdout
    assert "2 of 2 runs done (ok 1, timeout 1), 0 left" in status


def test_the_default_run_timeout_comes_from_the_spec(tmp_path):
    from drifteval.campaign.launch import run_timeout
    from drifteval.campaign.spec import load_campaign

    campaign = load_campaign(write_spec(tmp_path / "c.toml", speeds=(20, 25), distance_m=150))
    # simulated-time limit max(60 s, 4 * 150 m / 20 m/s) = 60 s: 20 x 60 s at real time + 120 s
    assert run_timeout(campaign) == pytest.approx(20 * 60.0 + 120.0)
    assert run_timeout(campaign, 7.0) == 7.0
    spec = tmp_path / "c.toml"
    spec.write_text(spec.read_text().replace("seed = 1", "seed = 1\nrun_timeout_s = 90"))
    assert run_timeout(load_campaign(spec)) == 90.0
    bad = run_cli("run", spec, "--results", tmp_path / "r", "--run-timeout", "-1")
    assert "--run-timeout must be a number of seconds > 0" in one_error_line(bad)


# -- 3. a damaged run file -----------------------------------------------------------------------


def test_a_truncated_run_file_is_quarantined_and_rerun(tmp_path, reference):
    spec, ref = reference
    res = tmp_path / "r"
    assert run_cli("run", spec, "--results", res, "--jobs", 1).exit_code == 0
    store = CampaignStore(res / "c")
    victim, headless = sorted(store.loose_files())[:2]
    victim.write_bytes(victim.read_bytes()[: victim.stat().st_size // 2])  # truncated
    import pyarrow as pa
    import pyarrow.parquet as pq

    pq.write_table(pa.table({"run_id": [headless.stem]}), headless)  # no schema columns

    status = run_cli("status", res / "c")
    assert status.exit_code == 0, status.output
    assert "2 of 4 runs done (ok 2), 2 left" in status.stdout
    assert "2 damaged run file(s) counted as not done" in status.stdout
    table = json.loads(run_cli("table", res / "c", "--format", "json").stdout)
    assert sum(r["n_done"] for r in table) == 2
    query = run_cli("query", res / "c", "SELECT count(*) AS n FROM runs", "--format", "csv")
    assert query.exit_code == 0 and query.stdout.split() == ["n", "2"]

    result = run_cli("resume", res / "c", "--jobs", 1)
    assert result.exit_code == 0, result.output
    warnings = [line for line in result.stderr.splitlines() if line.startswith("warning: ")]
    assert len(warnings) == 2 and all("moved to" in w for w in warnings)
    assert "4 runs, 2 done, 2 to run" in result.stderr
    assert sorted(p.name for p in store.quarantined_files()) == sorted([victim.name,
                                                                        headless.name])
    status = run_cli("status", res / "c").stdout
    assert "4 of 4 runs done (ok 4), 0 left" in status
    assert f"2 damaged file(s) set aside in {store.quarantine_dir}" in status
    pd.testing.assert_frame_equal(computed(rows(res / "c")), computed(rows(ref)),
                                  check_exact=True)


# -- 4. other code on resume ---------------------------------------------------------------------


def test_a_source_or_version_change_is_refused_on_resume(tmp_path, monkeypatch, count_runs):
    spec = write_spec(tmp_path / "c.toml", sets=2)
    res = tmp_path / "r"
    assert run_cli("run", spec, "--results", res, "--jobs", 1, "--max-runs", 2).exit_code == 0
    manifest = json.loads((res / "c" / "manifest.json").read_text())
    prov = manifest["provenance"]
    assert set(provenance.ROW_COLUMNS) <= set(prov) and prov["numpy_version"]
    row = rows(res / "c").iloc[0]
    assert all(row[c] == prov[c] for c in provenance.ROW_COLUMNS)  # every row carries it

    real = provenance.current()
    before = snapshot(res / "c")
    for change, words in [({"numpy_version": "0.0.1"}, f"numpy {real['numpy_version']} -> 0.0.1"),
                          ({"source_hash": "f" * 16}, f"source_hash {real['source_hash']} -> ")]:
        monkeypatch.setattr(provenance, "current", lambda change=change: {**real, **change})
        for args in (["resume", res / "c"], ["run", spec, "--results", res, "--extend"]):
            err = one_error_line(run_cli(*args, "--jobs", 1))
            assert words in err and "--allow-code-change" in err
        assert snapshot(res / "c") == before and len(count_runs) == 2

    result = run_cli("resume", res / "c", "--jobs", 1, "--allow-code-change")
    assert result.exit_code == 0, result.output
    assert len(count_runs) == 4
    assert "MIXED PROVENANCE: rows of 2 code versions" in result.stdout
    manifest = json.loads((res / "c" / "manifest.json").read_text())
    assert manifest["mixed_provenance"] is True
    assert manifest["provenance"]["source_hash"] == "f" * 16
    assert manifest["provenance_history"][0]["source_hash"] == real["source_hash"]
    # from now on the new provenance is the folder's: resuming with it is no change
    assert run_cli("resume", res / "c", "--jobs", 1).exit_code == 0




# -- 5. query escapes ----------------------------------------------------------------------------


@pytest.mark.parametrize("sql", [
    "COPY (SELECT 1) TO '{folder}/x.csv'",
    "COPY (SELECT 1) TO 'x.csv'",
    "ATTACH '{folder}/evil.db' AS evil; CREATE TABLE evil.t AS SELECT 1",
    "SELECT * FROM read_csv('/etc/passwd')",
    "SELECT * FROM read_text('{folder}/../../outside.txt')",
    "COPY (SELECT * FROM runs LIMIT 0) TO '{run_file}' (FORMAT parquet)",
    "SELECT 1; COPY runs TO '{run_file}'",
    "INSTALL httpfs",
    "LOAD httpfs",
    "SET enable_external_access = true; SELECT * FROM read_csv('/etc/passwd')",
    "CREATE TABLE t AS SELECT 1",
    "EXPORT DATABASE '{folder}/dump'",
])
def test_a_query_cannot_write_or_read_outside_the_folder(reference, tmp_path, sql, monkeypatch):
    _, folder = reference
    (folder.parent.parent / "outside.txt").write_text("secret")
    run_file = sorted(CampaignStore(folder).loose_files())[0]
    monkeypatch.chdir(tmp_path)
    before = snapshot(folder)
    result = run_cli("query", folder, sql.format(folder=folder, run_file=run_file))
    err = one_error_line(result)
    assert "read-only" in err or "Permission Error" in err, err
    assert "secret" not in result.output and "root:" not in result.output
    assert snapshot(folder) == before and not list(tmp_path.iterdir())


def test_a_query_may_read_inside_the_folder(reference):
    _, folder = reference
    run_file = sorted(CampaignStore(folder).loose_files())[0]
    result = run_cli("query", folder, f"SELECT run_id FROM read_parquet('{run_file}')",
                     "--format", "csv")
    assert result.exit_code == 0, result.output
    assert result.stdout.split() == ["run_id", run_file.stem]


# -- 6. a full disk, an unusable folder, a damaged manifest --------------------------------------


def _no_space(*args, **kwargs):
    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))


def test_a_full_disk_is_one_line_and_leaves_the_store_as_it_was(tmp_path, monkeypatch):
    import pyarrow.parquet as pq

    spec = write_spec(tmp_path / "c.toml", sets=2)
    res = tmp_path / "r"
    assert run_cli("run", spec, "--results", res, "--jobs", 1, "--max-runs", 2).exit_code == 0
    before = snapshot(res / "c")
    monkeypatch.setattr(pq, "write_table", _no_space)
    err = one_error_line(run_cli("resume", res / "c", "--jobs", 1), after_log=True)
    assert "No space left on device" in err and "/traces/" in err  # the first write of a run
    assert snapshot(res / "c") == before

    # a new campaign that cannot write its first file (the lock, then the manifest) leaves no
    # folder behind
    monkeypatch.undo()
    monkeypatch.setattr(os, "fsync", _no_space)
    err = one_error_line(run_cli("run", spec, "--results", tmp_path / "new", "--jobs", 1))
    assert "No space left on device" in err and "nothing was changed" in err
    assert not (tmp_path / "new" / "c").exists()
    monkeypatch.undo()
    from drifteval.campaign import store as store_module

    real_bytes = store_module.atomic_write_bytes
    monkeypatch.setattr(store_module, "atomic_write_bytes", lambda path, data: (
        real_bytes(path, data) if path.name != "manifest.json" else store_module._guard(
            path, lambda: _no_space())))
    err = one_error_line(run_cli("run", spec, "--results", tmp_path / "new", "--jobs", 1),
                         after_log=False)
    assert "No space left on device" in err and "manifest.json" in err
    assert not (tmp_path / "new" / "c").exists()


def test_an_unusable_results_folder_or_manifest_is_one_line(tmp_path, reference):
    spec, _ = reference
    afile = tmp_path / "afile"
    afile.write_text("x")
    assert "--results must be a folder" in one_error_line(
        run_cli("run", spec, "--results", afile))
    assert "cannot use" in one_error_line(run_cli("run", spec, "--results", afile / "sub"))
    assert afile.read_text() == "x"

    res = tmp_path / "r"
    assert run_cli("run", spec, "--results", res, "--jobs", 1, "--max-runs", 1).exit_code == 0
    manifest = res / "c" / "manifest.json"
    manifest.write_text('{"spec": {"campaign": ')  # cut short
    before = snapshot(res / "c")
    for args in (["run", spec, "--results", res, "--jobs", 1], ["resume", res / "c"],
                 ["status", res / "c"], ["table", res / "c"]):
        err = one_error_line(run_cli(*args))
        assert f"{manifest} is damaged" in err
    assert snapshot(res / "c") == before
    # a query needs no manifest: the rows are still there to read
    assert run_cli("query", res / "c", "SELECT count(*) FROM runs").exit_code == 0

    for cmd in ("resume", "status", "table"):
        err = one_error_line(run_cli(cmd, tmp_path / "nowhere"))
        assert "is not a directory" in err
    refused = one_error_line(run_cli("query", tmp_path / "nowhere", "SELECT 1"))
    assert "is not a directory" in refused


# -- 7. the launcher killed ten times ------------------------------------------------------------


@pytest.mark.slow
def test_ten_sigkills_of_the_launcher_then_resume_give_the_uninterrupted_rows(tmp_path):
    # 480 ESC runs: 30 batches of BATCH_LANES = 16 (a launch stores one to three batches, each
    # well under a second, before its kill)
    spec = write_spec(tmp_path / "c.toml", sets=240, speeds=(20, 25), distance_m=400)
    reference = run_cli("run", spec, "--results", tmp_path / "ref", "--jobs", 2)
    assert reference.exit_code == 0, reference.output
    res = tmp_path / "r"
    folder = res / "c"
    # compact at every launch, so kills also land in compactions
    env = dict(os.environ, DRIFTEVAL_COMPACT_MIN_FILES="1")
    rng = random.Random(12)
    command = [*DRIFTEVAL, "run", str(spec), "--results", str(res), "--jobs", "2",
               "--allow-code-change"]  # the sources may be edited meanwhile (not under test)
    kills, progress = 0, []
    t_end = time.monotonic() + 400.0
    while kills < 10:
        assert time.monotonic() < t_end, f"only {kills} kills in time"
        before = len(CampaignStore(folder).done_ids()) if folder.exists() else 0
        proc = subprocess.Popen(command, env=env, stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL)
        # a random moment once this launch is under way: after its first stored run (or 30 s,
        # on a loaded machine), plus up to 0.5 s, so kills land in runs, writes and compactions
        t_wait = time.monotonic() + 30.0
        while proc.poll() is None and time.monotonic() < t_wait:
            if folder.exists() and len(CampaignStore(folder).done_ids()) > before:
                break
            time.sleep(0.05)
        time.sleep(rng.uniform(0.0, 0.5))
        if proc.poll() is not None:  # it finished first: start over with fewer runs done
            assert proc.returncode == 0
            break
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        kills += 1
        progress.append(len(CampaignStore(folder).done_ids()))
    final = subprocess.run(command, env=env, capture_output=True, text=True, timeout=120)
    assert final.returncode == 0, final.stderr
    assert kills == 10, "the campaign finished before ten kills"
    assert 0 < max(progress) < 480, progress  # runs were stored between kills
    assert not CampaignStore(folder).loose_files()  # and compacted
    assert not list(folder.rglob(".*.tmp"))
    got, want = rows(folder), rows(tmp_path / "ref" / "c")
    assert len(got) == 480 and (got.status == "ok").all()
    keep = [c for c in want.columns if c not in PROVENANCE_COLUMNS + CODE_COLUMNS]
    pd.testing.assert_frame_equal(got[keep], want[keep], check_exact=True)
