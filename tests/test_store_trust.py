"""Folders that other people's files cannot wedge: damaged traces, glob characters in a path,
copied and renamed folders, damaged manifests, and ``drifteval check``."""

from __future__ import annotations

import json
import os
import shutil

import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from drifteval.campaign.store import CampaignStore
from drifteval.cli import app

runner = CliRunner()

SPEC = """
[campaign]
name = "{name}"
seed = 5
[scenario]
kind = "s2"
distance_m = 60
[ice]
sets = {sets}
[grid]
controller = ["esc"]
v_ref_mps = [20]
"""


@pytest.fixture(autouse=True)
def loose_files(monkeypatch):
    monkeypatch.setenv("DRIFTEVAL_COMPACT_MIN_FILES", "1000")  # one file per run


def _run(tmp_path, results, name="a", sets=2, extra=()):
    spec = tmp_path / f"{name}.toml"
    spec.write_text(SPEC.format(name=name, sets=sets))
    result = runner.invoke(app, ["run", str(spec), "--results", str(results), "--jobs", "1",
                                 *extra])
    return result, results / name


def _rows(folder):
    table = CampaignStore(folder).read_rows().to_pandas().sort_values("run_id")
    keep = [c for c in table.columns if c not in ("wall_time_s", "started_at", "worker_pid",
                                                  "worker_core", "worker_core_shared",
                                                  "batch_size", "batch_id")]
    return table[keep].reset_index(drop=True)


def _damage(path, data=b"\x00not parquet at all\x01" * 20):
    path.write_bytes(data)


def test_a_damaged_trace_is_left_out_of_query_counted_by_status_and_rerun_by_resume(tmp_path):
    result, folder = _run(tmp_path, tmp_path / "res")
    assert result.exit_code == 0, result.output
    store = CampaignStore(folder)
    before = _rows(folder)
    victim = before["run_id"][0]
    good_trace = pq.read_table(store.trace_path(victim)).to_pandas()
    _damage(store.trace_path(victim))

    out = runner.invoke(app, ["query", str(folder), "SELECT DISTINCT run_id FROM traces",
                              "--format", "csv"])
    assert out.exit_code == 0, out.output
    assert victim not in out.stdout and before["run_id"][1] in out.stdout
    assert "1 damaged trace file(s) left out of the view 'traces'" in out.output
    status = runner.invoke(app, ["status", str(folder)])
    assert "1 run(s) with a damaged or set-aside trace" in status.output, status.output
    check = runner.invoke(app, ["check", str(folder)])
    assert check.exit_code == 1 and "not a Parquet file" in check.output, check.output

    again = runner.invoke(app, ["resume", str(folder), "--jobs", "1"])
    assert again.exit_code == 0, again.output
    assert "1 with a damaged trace" in again.output and "1 to run" in again.output
    assert [p.name for p in store.quarantined_files()] == [f"trace-{victim}.parquet"]
    after = _rows(folder)
    cols = [c for c in before.columns if not c.endswith("_version") and c != "git_commit"]
    assert after[cols].equals(before[cols])  # the rerun gives the same row ...
    new_trace = pq.read_table(store.trace_path(victim)).to_pandas()
    assert new_trace.equals(good_trace)  # ... and the same trace
    assert runner.invoke(app, ["check", str(folder)]).exit_code == 0


def test_a_folder_whose_every_trace_is_damaged_has_an_empty_traces_view(tmp_path):
    result, folder = _run(tmp_path, tmp_path / "res", sets=1)
    assert result.exit_code == 0, result.output
    for path in CampaignStore(folder).trace_files():
        _damage(path)
    out = runner.invoke(app, ["query", str(folder), "SELECT count(*) AS n FROM traces",
                              "--format", "json"])
    assert out.exit_code == 0, out.output
    assert json.loads(out.stdout) == [{"n": 0}]


def test_a_trace_set_aside_by_a_killed_launch_still_reruns_its_run(tmp_path):
    result, folder = _run(tmp_path, tmp_path / "res")
    assert result.exit_code == 0, result.output
    store = CampaignStore(folder)
    victim = sorted(store.done_ids())[0]
    _damage(store.trace_path(victim))
    store.quarantine_traces()  # what a launch does first; then it is killed
    assert store.traces_to_redo() == {victim}
    again = runner.invoke(app, ["resume", str(folder), "--jobs", "1"])
    assert again.exit_code == 0 and "1 to run" in again.output, again.output
    assert store.trace_path(victim).exists() and store.traces_to_redo() == set()


@pytest.mark.parametrize("name", ["we[ir]d", "st*r?", "it's"])
def test_query_works_in_a_folder_whose_path_has_glob_characters(tmp_path, name):
    result, folder = _run(tmp_path, tmp_path / name, sets=1)
    assert result.exit_code == 0, result.output
    out = runner.invoke(app, ["query", str(folder),
                              "SELECT count(DISTINCT t.run_id) AS n, count(r.run_id) > 0 AS j "
                              "FROM traces t JOIN runs r USING (run_id)", "--format", "json"])
    assert out.exit_code == 0, out.output
    assert json.loads(out.stdout) == [{"n": 1, "j": True}]


def test_resume_of_a_copied_folder_works_in_the_copy_and_leaves_the_original(tmp_path):
    result, folder = _run(tmp_path, tmp_path / "res")
    assert result.exit_code == 0, result.output
    backup = tmp_path / "res" / "a-backup"
    shutil.copytree(folder, backup)
    removed = sorted(CampaignStore(backup).loose_files())[0]
    removed.unlink()
    original = sorted(p.name for p in (folder / "runs").iterdir())
    again = runner.invoke(app, ["resume", str(backup), "--jobs", "1"])
    assert again.exit_code == 0, again.output
    assert f"-> {backup}" in again.output and "1 to run" in again.output
    assert removed.exists()
    assert sorted(p.name for p in (folder / "runs").iterdir()) == original
    assert set(_rows(backup)["campaign"]) == {"a"}


def test_run_into_a_renamed_folder_needs_the_same_spec(tmp_path):
    result, folder = _run(tmp_path, tmp_path / "res")
    assert result.exit_code == 0, result.output
    os.rename(folder, tmp_path / "res" / "b")  # the folder of a spec named b now holds a
    same, _ = _run(tmp_path, tmp_path / "res", name="b")
    assert same.exit_code == 0, same.output
    assert "holds this spec as the campaign 'a'" in same.output and "0 to run" in same.output
    other, _ = _run(tmp_path, tmp_path / "res", name="b", sets=3, extra=["--extend"])
    assert other.exit_code == 2
    assert "holds the campaign 'a' (its manifest), not 'b'" in other.output
    assert "[ice].sets: 2 -> 3" in other.output and "Traceback" not in other.output
    assert len(CampaignStore(tmp_path / "res" / "b").done_ids()) == 2


def test_a_manifest_whose_history_is_not_a_list_is_one_line_and_nothing_changes(tmp_path):
    result, folder = _run(tmp_path, tmp_path / "res")
    assert result.exit_code == 0, result.output
    manifest = json.loads((folder / "manifest.json").read_text())
    manifest["history"] = "x"
    (folder / "manifest.json").write_text(json.dumps(manifest))
    before = sorted(p.name for p in folder.rglob("*"))
    out, _ = _run(tmp_path, tmp_path / "res", sets=3, extra=["--extend"])
    assert out.exit_code == 2 and "'history' is str, not a list" in out.output, out.output
    assert "Traceback" not in out.output and len(out.output.strip().splitlines()) == 1
    assert sorted(p.name for p in folder.rglob("*")) == before


def test_resume_of_a_manifest_with_two_specs_does_not_suggest_an_option_resume_lacks(tmp_path):
    result, folder = _run(tmp_path, tmp_path / "res")
    assert result.exit_code == 0, result.output
    manifest = json.loads((folder / "manifest.json").read_text())
    manifest["spec_text"] = manifest["spec_text"].replace("sets = 2", "sets = 3")
    (folder / "manifest.json").write_text(json.dumps(manifest))
    out = runner.invoke(app, ["resume", str(folder)])
    assert out.exit_code == 2, out.output
    assert "holds two different specs" in out.output and "[ice].sets: 2 -> 3" in out.output
    assert "rerun with --extend" not in out.output and "drifteval run SPEC" in out.output


def test_check_of_a_sound_folder_finds_nothing_and_of_a_torn_part_names_it(tmp_path,
                                                                           monkeypatch):
    result, folder = _run(tmp_path, tmp_path / "res", sets=3)
    assert result.exit_code == 0, result.output
    ok = runner.invoke(app, ["check", str(folder)])
    assert ok.exit_code == 0 and "nothing to repair" in ok.output, ok.output
    store = CampaignStore(folder)
    store.acquire_lock()
    try:
        store.compact(min_files=1)
    finally:
        store.release_lock()
    part = store.part_files()[0]
    data = part.read_bytes()
    (folder / "runs" / ".x.parquet.tmp").write_bytes(b"")
    part.write_bytes(data[:4] + bytes(b ^ 0xFF for b in data[4:40]) + data[40:])
    bad = runner.invoke(app, ["check", str(folder)])
    assert bad.exit_code == 1, bad.output
    assert "runs/parts/part-00000001.parquet" in bad.output
    assert "1 temporary file(s) of an interrupted writer" in bad.output
    assert part.read_bytes() != data and (folder / "runs" / ".x.parquet.tmp").exists()
