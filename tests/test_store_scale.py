"""The store at scale: loose run files compact into a few parts atomically and idempotently (the
live row of a run never changes, whatever was killed when), tables and status come from DuckDB
over the parts and the loose files, damaged parts are set aside, and `drifteval bench store`
runs end to end on a small N."""

import json

import pandas as pd
import pyarrow.parquet as pq
import pytest

from drifteval.campaign import store as store_module
from drifteval.campaign.aggregate import expected_runs, status_table, summary_table
from drifteval.campaign.expand import expand
from drifteval.campaign.spec import parse_campaign
from drifteval.campaign.store import CampaignStore
from tests.helpers import TWO_RUN_SPEC, fake_result, run_cli

SPEC_40 = TWO_RUN_SPEC.replace("sets = 2", "sets = 20").replace("v_ref_mps = [20]", "v_ref_mps = [20, 25]")


@pytest.fixture
def filled(tmp_path):
    """A store with a fake row for each of 40 runs, one loose file each."""
    campaign = parse_campaign(SPEC_40)
    runs = expand(campaign)
    store = CampaignStore(tmp_path / "st")
    for k, run in enumerate(runs):
        store.write_result(fake_result(run, max_abs_lat_err_m=0.1 * k,
                                       status="ok" if k % 7 else "error"), run,
                           spec_hash="abc", git_commit=None)
    return campaign, runs, store


def frame(store: CampaignStore) -> pd.DataFrame:
    return store.read_rows().to_pandas()


def test_compaction_keeps_every_row_and_is_idempotent(filled):
    campaign, runs, store = filled
    before = frame(store)
    table_before = summary_table(campaign, store)
    assert store.compact(min_files=41) == 0 and len(store.loose_files()) == 40  # below threshold
    assert store.compact(min_files=1) == 40
    assert not store.loose_files() and len(store.part_files()) == 1
    pd.testing.assert_frame_equal(frame(store), before, check_exact=True)
    pd.testing.assert_frame_equal(summary_table(campaign, store), table_before, check_exact=True)
    assert store.done_ids() == {r.run_id for r in runs}
    part = store.part_files()[0]
    assert store.compact(min_files=1) == 0 and store.part_files() == [part]  # nothing to do
    assert pq.read_table(part).num_rows == 40


def test_a_killed_compaction_changes_no_live_row(filled):
    """Killed after the part is durable but before the loose files are removed: the rows are in
    both; the loose copy wins and the next compaction shadows the part's row."""
    campaign, runs, store = filled
    before = frame(store)
    copies = {p.name: p.read_bytes() for p in store.loose_files()}
    store.compact(min_files=1)
    for name, data in copies.items():  # what a kill between the two steps leaves
        (store.runs_dir / name).write_bytes(data)
    pd.testing.assert_frame_equal(frame(store), before, check_exact=True)
    store.compact(min_files=1)
    assert len(store.part_files()) == 2 and not store.loose_files()
    pd.testing.assert_frame_equal(frame(store), before, check_exact=True)


def test_a_rerun_shadows_the_compacted_row_and_parts_merge(filled, monkeypatch):
    campaign, runs, store = filled
    store.compact(min_files=1)
    failed = [r for k, r in enumerate(runs) if k % 7 == 0]
    for run in failed:  # --retry-failed: new loose rows for runs already in a part
        store.write_result(fake_result(run, max_abs_lat_err_m=99.0), run, spec_hash="abc",
                           git_commit=None)
    rows = frame(store).set_index("run_id")
    assert (rows.loc[[r.run_id for r in failed], "status"] == "ok").all()
    assert (rows.loc[[r.run_id for r in failed], "max_abs_lat_err_m"] == 99.0).all()
    status = status_table(campaign, store)
    assert status["ok"].sum() == 40 and status["left"].sum() == 0
    monkeypatch.setattr(store_module, "MAX_PARTS", 1)
    store.compact(min_files=1)  # a second part, then both merged into one
    assert len(store.part_files()) == 1 and pq.read_table(store.part_files()[0]).num_rows == 40
    pd.testing.assert_frame_equal(frame(store).set_index("run_id"), rows, check_exact=True)


def test_tables_and_status_count_parts_and_loose_files_alike(filled):
    campaign, runs, store = filled
    loose_table, loose_status = summary_table(campaign, store), status_table(campaign, store)
    store.compact(min_files=1)  # then 5 reruns as loose files over the part
    for run in runs[:5]:
        store.write_result(fake_result(run, status="error"), run, spec_hash="abc",
                           git_commit=None)
    mixed = status_table(campaign, store)
    assert mixed["error"].sum() == loose_status["error"].sum() + sum(
        1 for k in range(5) if k % 7)
    assert list(loose_table.n_expected) == [20, 20] and loose_table.n_done.sum() == 40
    rows = frame(store)
    got = summary_table(campaign, store).set_index("v_ref_mps")
    for v, sel in rows.groupby("v_ref_mps"):
        ok = sel[sel.status == "ok"]
        # fake_result's error rows hold metrics: runs the controller ended, counted in the median
        assert got.loc[v, "n_ok"] == len(ok) and got.loc[v, "n_ended"] == len(sel) - len(ok)
        assert got.loc[v, "median_max_abs_lat_err_m"] == pytest.approx(sel.max_abs_lat_err_m.median())


def test_a_damaged_part_is_set_aside_and_its_runs_count_as_not_done(filled):
    campaign, runs, store = filled
    store.compact(min_files=1)
    part = store.part_files()[0]
    part.write_bytes(part.read_bytes()[:200])
    assert store.done_ids() == set() and store.read_rows().num_rows == 0
    assert status_table(campaign, store)["left"].sum() == 40
    logs = []
    store.acquire_lock()
    try:
        store.compact(log=logs.append)
    finally:
        store.release_lock()
    assert len(logs) == 1 and "moved to" in logs[0] and not store.part_files()
    assert [p.name for p in store.quarantined_files()] == [part.name]


def test_the_expected_runs_are_cached_per_spec_and_sources(filled):
    campaign, runs, store = filled
    from drifteval.campaign.aggregate import write_expected

    table = expected_runs(campaign)
    assert table["run_id"].to_pylist() == [r.run_id for r in runs]
    write_expected(campaign, store, table)
    assert store.read_expected({"spec_hash": "other", "source_hash": "x"}) is None
    assert expected_runs(campaign, store, runs=lambda: iter(())).equals(table)  # from the cache



def test_a_reader_that_expands_caches_the_expected_runs(filled, monkeypatch):
    """After a change of the sources the first table expands the spec and caches the result;
    the next reader reads it; a folder that cannot be written is only read."""
    from drifteval.campaign import provenance

    campaign, runs, store = filled
    store.write_manifest({"spec": campaign.to_dict()})
    assert not store.expected_path.exists()
    table = summary_table(campaign, store)
    assert store.expected_path.exists()
    cached = expected_runs(campaign, store, runs=lambda: iter(()))  # no expansion: the cache
    assert cached["run_id"].to_pylist() == [r.run_id for r in runs]
    monkeypatch.setattr(provenance, "source_hash", lambda: "edited")
    assert expected_runs(campaign, store, runs=lambda: iter(())).num_rows == 0  # a miss
    assert expected_runs(campaign, store).num_rows == 40  # expanded again, and cached
    assert expected_runs(campaign, store, runs=lambda: iter(())).num_rows == 40

    def refuse(*args, **kwargs):
        raise store_module.StoreError("read-only")

    store.expected_path.unlink()
    monkeypatch.setattr(store, "write_expected", refuse)
    pd.testing.assert_frame_equal(summary_table(campaign, store), table, check_exact=True)
    assert not store.expected_path.exists()


def test_bench_store_runs_end_to_end(tmp_path):
    result = run_cli("bench", "store", 40, "--dry-run-runs", 40, "--json", "--dir", tmp_path)
    assert result.exit_code == 0, result.output
    d = json.loads(result.stdout)
    assert d["n_runs"] == 40 and d["n_parts"] == 1 and d["dry_run_runs"] == 40
    for key in ("table_cli", "status_cli", "resume_check_cli", "dry_run_cli"):
        assert d[key]["wall_s"] > 0
