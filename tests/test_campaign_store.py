"""The results folder: a run is done exactly when its file exists (temporary files never count),
one process at a time holds a folder (a killed holder's lock is taken over), rows follow the
explicit schema, and two workers get two cores."""

import json
import os
import subprocess
import sys
import textwrap

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from drifteval.campaign.expand import expand
from drifteval.campaign.spec import parse_campaign
from drifteval.campaign.store import CampaignStore, LockError, run_schema
from tests.helpers import TWO_RUN_SPEC, fake_result


def test_a_run_is_done_when_its_file_exists_and_temporary_files_never_count(tmp_path):
    runs = expand(parse_campaign(TWO_RUN_SPEC))
    store = CampaignStore(tmp_path / "st")
    store.runs_dir.mkdir(parents=True)
    # what a writer killed mid-write leaves behind
    (store.runs_dir / f".{runs[0].run_id}.parquet.123.tmp").write_bytes(b"PAR1 half")
    (store.runs_dir / f"{runs[0].run_id}.parquet.tmp").write_bytes(b"PAR1 half")
    assert store.done_ids() == set()
    store.write_result(fake_result(runs[0]), runs[0], spec_hash="abc", git_commit=None)
    assert store.done_ids() == {runs[0].run_id}
    assert [p.name for p in store.runs_dir.glob(".*.tmp")] != []  # a stray one is still there
    assert store.clean_tmp() == 1
    assert not list(store.runs_dir.glob(".*.tmp"))


def test_rows_follow_the_explicit_schema_with_the_run_spec_in_the_metadata(tmp_path):
    runs = expand(parse_campaign(TWO_RUN_SPEC))
    store = CampaignStore(tmp_path / "st")
    store.write_result(fake_result(runs[0], esc_intervention_time_s=1.5), runs[0],
                       spec_hash="abc", git_commit="deadbeef")
    table = pq.read_table(store.run_path(runs[0].run_id))
    schema = table.schema
    assert schema.field("departed").type == pa.bool_()
    assert schema.field("ice_set").type == pa.int64()
    assert schema.field("started_at").type == pa.timestamp("us", tz="UTC")
    assert schema.field("patch0_length_m").type == pa.float64()
    assert schema.field("esc_intervention_time_s").type == pa.float64()  # controller's own keys
    base = run_schema(1)
    assert schema.names[: len(base)] == base.names
    row = table.to_pylist()[0]
    assert (row["spec_hash"], row["git_commit"], row["run_id"]) == ("abc", "deadbeef",
                                                                    runs[0].run_id)
    assert row["patch0_length_m"] == runs[0].patches[0]["length_m"]
    meta = json.loads(schema.metadata[b"drifteval.run_spec"])
    assert meta["run_id"] == runs[0].run_id and meta["scenario"]["distance_m"] == 150.0


def test_rows_read_by_id_and_column_are_those_of_the_full_read(tmp_path):
    """read_rows(run_ids, columns) reads only those files' columns: the same values as the
    full read, and a file under another run's name is skipped by both."""
    runs = expand(parse_campaign(TWO_RUN_SPEC))
    store = CampaignStore(tmp_path / "st")
    for k, run in enumerate(runs):
        store.write_result(fake_result(run, max_abs_lat_err_m=0.5 + k), run, spec_hash="abc",
                           git_commit=None)
    columns = ["status", "max_abs_lat_err_m"]
    full = store.read_rows().select(["run_id", *columns]).to_pylist()
    assert store.read_rows(columns=columns).to_pylist() == full
    one = store.read_rows([runs[1].run_id], columns=columns).to_pylist()
    assert one == [r for r in full if r["run_id"] == runs[1].run_id]
    alien = store.run_path("0" * 16)
    alien.write_bytes(store.run_path(runs[0].run_id).read_bytes())  # run 0's row, misnamed
    assert store.read_rows(["0" * 16], columns=columns).num_rows == 0
    assert store.read_rows(["0" * 16]).num_rows == 0


def test_a_second_holder_is_refused_and_a_stale_lock_taken_over(tmp_path):
    first, second = CampaignStore(tmp_path / "c"), CampaignStore(tmp_path / "c")
    assert first.acquire_lock() is None
    with pytest.raises(LockError, match=rf"is in use by pid {os.getpid()} on "):
        second.acquire_lock()
    assert second.lock_holder()["pid"] == os.getpid()
    first.release_lock()
    assert second.lock_holder() is None and not first.lock_path.exists()

    # a process that took the lock and was killed: its file stays, its flock is gone
    code = textwrap.dedent(f"""
        import os, sys
        from drifteval.campaign.store import CampaignStore
        CampaignStore({str(tmp_path / "c")!r}).acquire_lock()
        print(os.getpid(), flush=True)
        os._exit(0)
    """)
    dead_pid = int(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                                  check=True).stdout)
    assert json.loads(first.lock_path.read_text())["pid"] == dead_pid
    assert first.lock_holder() is None
    note = first.acquire_lock()
    assert note and f"took over a stale lock of pid {dead_pid}" in note
    assert "no longer running" in note
    first.release_lock()


def test_two_workers_get_two_cores_and_a_third_shares(tmp_path):
    if len(os.sched_getaffinity(0)) < 2:
        pytest.skip("needs 2 cores")
    code = textwrap.dedent("""
        import os, sys, time
        from drifteval.campaign import runner
        core = runner.pin_to_free_core()
        print(core, sorted(os.sched_getaffinity(0)), runner.CORE["shared"], flush=True)
        sys.stdin.read()  # hold the claim until the test closes stdin
    """)
    env = dict(os.environ, DRIFTEVAL_CORE_LOCKS=str(tmp_path / "cores"))
    procs, lines = [], []
    n = len(os.sched_getaffinity(0))
    try:
        for _ in range(n + 1):
            p = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE,
                                 stdout=subprocess.PIPE, text=True, env=env)
            procs.append(p)
            lines.append(p.stdout.readline().split(maxsplit=1))
    finally:
        for p in procs:
            p.stdin.close()
            p.wait(timeout=30)
    cores = [int(core) for core, _ in lines]
    assert sorted(cores[:n]) == sorted(os.sched_getaffinity(0))  # one core each
    assert all(rest.startswith(f"[{c}] False") for (_, rest), c in zip(lines[:n], cores))
    assert lines[n][1].endswith("True\n")  # the extra process is pinned but flagged as shared
