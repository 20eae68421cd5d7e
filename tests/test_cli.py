"""Command line: bad input is one line on stderr with exit code 2; --json has exactly the
contracted keys; a stored trace plots with its ice patches."""

import json

import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from drifteval.cli import app
from drifteval.sim.metrics import METRIC_COLUMNS

runner = CliRunner()


@pytest.mark.parametrize(
    "args, start",
    [
        (["simulate", "--scenario", "s7"], "Error: --scenario must be one of s1, s2, s3 (got 's7')"),
        (["simulate", "--speed", "-3"], "Error: --speed must be > 0 m/s (got -3)"),
        (["simulate", "--speed", "0"], "Error: --speed must be > 0 m/s (got 0)"),
        (["simulate", "--speed", "nan"], "Error: --speed must be > 0 m/s"),
        (["simulate", "--speed", "fast"], "Error: --speed must be a number in m/s (got 'fast')"),
        (["simulate", "--speed", "300"], "Error: --speed must be at most"),
        (["simulate", "--ice", "rear:995:10"], "Error: --ice ice patch rear at 995-1005 m is not"),
        (["simulate", "--ice", "rear:415"], "Error: --ice bad ice patch 'rear:415'"),
        (["simulate", "--ice", "roof:415:10"], "Error: --ice bad ice patch 'roof:415:10': axle"),
        (["simulate", "--ice", "rear:abc:10"], "Error: --ice bad ice patch 'rear:abc:10'"),
        (["simulate", "--ice", "rear:415:-2"], "Error: --ice bad ice patch 'rear:415:-2'"),
        (["simulate", "--controller", "pid"], "Error: --controller unknown controller 'pid'; available: esc, mpc"),
        (["simulate", "--no-ice", "--ice", "rear:415:10"], "Error: --no-ice cannot be combined"),
        (["simulate", "--trace", "run.csv"], "Error: --trace must end in .parquet"),
        (["simulate", "--trace-every", "0"], "Error: --trace-every must be >= 1"),
        (["road", "--plot", "road.pdf"], "Error: --plot must end in .png or .svg"),
        (["plot", "trace", "missing.parquet"], "Error: TRACE is not a file"),
    ],
)
def test_bad_input_is_one_line_exit_2(args, start):
    result = runner.invoke(app, args)
    assert result.exit_code == 2, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(start), result.stderr
    assert "Traceback" not in result.output and result.stdout == ""


def test_plot_trace_rejects_a_non_trace_file(tmp_path):
    bogus = tmp_path / "x.parquet"
    bogus.write_text("not parquet")
    result = runner.invoke(app, ["plot", "trace", str(bogus), "-o", str(tmp_path / "x.png")])
    assert result.exit_code == 2 and result.stderr.startswith("Error: TRACE is not a drifteval")


@pytest.mark.slow
def test_simulate_json_trace_and_plot(tmp_path):
    trace = tmp_path / "run.parquet"
    result = runner.invoke(app, ["simulate", "--scenario", "s2", "--controller", "esc",
                                 "--speed", "25", "--ice", "rear:415:10", "--ice", "both:600:8",
                                 "--trace", str(trace), "--json"])  # fmt: skip
    assert result.exit_code == 0, result.output
    row = json.loads(result.stdout)
    assert set(row) == set(METRIC_COLUMNS) | {"scenario", "controller", "v_ref_mps",
                                              "esc_intervention_time_s",
                                              "esc_first_intervention_s_m"}
    assert (row["scenario"], row["controller"], row["v_ref_mps"]) == ("s2", "esc", 25.0)
    assert row["status"] == "ok" and row["distance_m"] >= 800.0

    # --ice replaced the paper's patches, and the file says so
    meta = json.loads(pq.read_schema(trace).metadata[b"drifteval.scenario"])
    assert [(p["axle"], p["start_m"], p["length_m"]) for p in meta["friction"]["patches"]] == [
        ("rear", 415.0, 10.0), ("both", 600.0, 8.0)]

    png = tmp_path / "run.png"
    result = runner.invoke(app, ["plot", "trace", str(trace), "-o", str(png)])
    assert result.exit_code == 0, result.output
    assert png.stat().st_size > 10_000


@pytest.mark.slow
def test_road_describes_and_plots(tmp_path):
    png = tmp_path / "road.png"
    result = runner.invoke(app, ["road", "--plot", str(png)])
    assert result.exit_code == 0, result.output
    assert "R_min = 198 m" in result.stdout and "rear axle" in result.stdout
    assert png.stat().st_size > 10_000


def test_help_texts():
    for args in ([], ["simulate"], ["plot", "trace"], ["road"], ["demo"]):
        result = runner.invoke(app, [*args, "--help"])
        assert result.exit_code == 0
    assert "AXLE:START_M:LENGTH_M" in runner.invoke(app, ["simulate", "--help"]).stdout
