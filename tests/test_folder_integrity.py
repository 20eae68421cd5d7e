"""A campaign folder stands alone and every file in it is checked against its name: a trace
under another run's name is damage (``check`` says so and exits 1, the ``traces`` view leaves it
out, a resume reruns that run and gets its trace back bit for bit), and the road of a spec that
names a ``knots_file`` is read from the manifest by every command that reads the folder,
wherever it runs and whatever the file holds now; ``run`` and ``--extend`` with a changed file
are refused, naming it."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from drifteval.campaign.query import run_query
from drifteval.campaign.store import CampaignStore
from drifteval.cli import app
from drifteval.sim.trace_io import TRACE_RUN_ID_KEY, read_trace, trace_run_id, write_trace

runner = CliRunner()

SPEC = """
[campaign]
name = "alone"
seed = 4
[scenario]
kind = "s2"
distance_m = 150
[road]
knots_file = "road.csv"
[ice]
sets = 2
patches = [ { axle = "rear", start_m = { uniform = [60, 90] }, length_m = 10 } ]
[grid]
controller = ["esc"]
v_ref_mps = [20]
"""
ROAD = "s_m,kappa_per_m\n0,0\n40,0\n80,{k}\n140,{k}\n180,0\n300,0\n"


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    """A finished two-run campaign whose road comes from a knots file beside its spec."""
    root = tmp_path_factory.mktemp("made")
    (root / "road.csv").write_text(ROAD.format(k=0.004))
    (root / "c.toml").write_text(SPEC)
    out = runner.invoke(app, ["run", str(root / "c.toml"), "--results", str(root / "res"),
                              "--jobs", "1"])
    assert out.exit_code == 0, out.output
    return root


@pytest.fixture
def work(made, tmp_path):
    """A copy of the campaign, its spec and its knots file: (spec folder, campaign folder)."""
    shutil.copytree(made, tmp_path / "w")
    return tmp_path / "w", tmp_path / "w" / "res" / "alone"


def _data(path: Path):
    return pq.read_table(path).replace_schema_metadata(None)


def test_a_trace_under_another_runs_name_is_found_left_out_and_run_again(work, count_runs):
    _, folder = work
    store = CampaignStore(folder)
    a, b = sorted(p.stem for p in store.trace_files())
    own_b = _data(store.trace_path(b))
    shutil.copyfile(store.trace_path(a), store.trace_path(b))  # cp traces/<a> traces/<b>

    out = runner.invoke(app, ["check", str(folder)])
    assert out.exit_code == 1, out.output
    assert f"traces/{b}.parquet: is the trace of run '{a}': would be set aside" in out.stdout

    warnings = []
    view = run_query(store, "SELECT run_id, count(*) AS n FROM traces GROUP BY run_id",
                     warn=warnings.append)
    assert dict(zip(view.run_id, view.n)) == {a: _data(store.trace_path(a)).num_rows}
    assert len(warnings) == 1 and f"{b}.parquet" in warnings[0]

    out = runner.invoke(app, ["resume", str(folder), "--jobs", "1"])
    assert out.exit_code == 0, out.output
    assert count_runs == [b]  # only the run whose trace was not its own
    assert _data(store.trace_path(b)).equals(own_b)  # deterministic: its own trace is back
    assert trace_run_id(store.trace_path(b)) == b
    assert (folder / "quarantine" / f"trace-{b}.parquet").is_file()
    out = runner.invoke(app, ["check", str(folder)])
    assert out.exit_code == 0 and "nothing to repair" in out.stdout, out.output


def test_a_trace_written_before_traces_had_their_key_is_known_by_the_row_it_stores(work):
    """Every campaign trace has carried its row (with ``run_id``) in its metadata: an older one
    is read by it; a trace that names no run (``simulate --trace``'s) is no run's."""
    _, folder = work
    store = CampaignStore(folder)
    a, b = sorted(p.stem for p in store.trace_files())
    table = pq.read_table(store.trace_path(a))
    meta = {k: v for k, v in table.schema.metadata.items() if k != TRACE_RUN_ID_KEY}
    pq.write_table(table.replace_schema_metadata(meta), store.trace_path(a))  # as written before
    assert trace_run_id(store.trace_path(a)) == a
    assert store.damaged_traces(full=True) == []

    shutil.copyfile(store.trace_path(a), store.trace_path(b))
    assert store.damaged_traces() == [(store.trace_path(b), f"is the trace of run '{a}'")]
    with pytest.raises(ValueError, match=f"is the trace of run {a}, not run {b}'s"):
        read_trace(store.trace_path(b), run_id=b)  # what the report and analyses read

    frame, scenario = read_trace(store.trace_path(a))
    write_trace(store.trace_path(b), frame, scenario)  # a trace of no campaign run
    assert store.damaged_traces() == [(store.trace_path(b), "names no run (not a trace of a "
                                                            "campaign's run)")]


def test_a_folder_reads_its_road_from_its_manifest_wherever_it_is_read(work, tmp_path,
                                                                       monkeypatch, count_runs):
    spec_dir, folder = work
    (spec_dir / "road.csv").write_text(ROAD.format(k=0.003))  # the file changed since the run
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (elsewhere / "road.csv").write_text(ROAD.format(k=-0.004))  # and another one here
    monkeypatch.chdir(elsewhere)

    out = runner.invoke(app, ["status", str(folder)])
    assert out.exit_code == 0 and "alone: 2 of 2 runs done (ok 2)" in out.stdout, out.output
    assert "not runs of this spec" not in out.stdout
    out = runner.invoke(app, ["table", str(folder)])
    assert out.exit_code == 0 and "2 of 2 runs (complete)" in out.stdout, out.output
    out = runner.invoke(app, ["check", str(folder)])
    assert out.exit_code == 0, out.output
    assert out.stdout.splitlines() == ["alone: 4 file(s) read in full, nothing to repair"]
    out = runner.invoke(app, ["report", str(folder), "-o", str(tmp_path / "report.html")])
    assert out.exit_code == 0, out.output
    assert "PARTIAL" not in (tmp_path / "report.html").read_text(encoding="utf-8")
    out = runner.invoke(app, ["resume", str(folder), "--jobs", "1"])
    assert out.exit_code == 0 and "2 runs, 2 done, 0 to run" in out.output, out.output
    assert count_runs == []

    spec = str(spec_dir / "c.toml")
    for extra in ([], ["--extend"]):
        out = runner.invoke(app, ["run", spec, "--results", str(folder.parent), "--jobs", "1",
                                  *extra])
        assert out.exit_code == 2, out.output
        assert (f"(the spec's [road] knots_file {spec_dir / 'road.csv'} is not the file the "
                f"folder was started with)") in out.stderr, out.stderr
    assert count_runs == []


def test_a_manifest_without_the_road_of_its_knots_file_is_damage_not_a_file_to_read(work):
    spec_dir, folder = work
    manifest = json.loads((folder / "manifest.json").read_text())
    del manifest["spec"]["road"]
    (folder / "manifest.json").write_text(json.dumps(manifest))
    out = runner.invoke(app, ["status", str(folder)])
    assert out.exit_code == 2, out.output
    line = out.stderr.strip()
    assert "\n" not in line and "[road].knots_file: the manifest stores no road for it" in line
