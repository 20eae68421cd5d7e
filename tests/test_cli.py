"""Command line: bad input is one line on stderr with exit code 2 (also for typer's own parse
errors: unknown options, missing arguments, bad choices and numbers); --json has exactly the
contracted keys; a run that does not end ok exits 3; a stored trace plots with its ice patches;
every command's help renders as flowing text."""

import json

import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from drifteval.cli import app
from drifteval.sim.metrics import METRIC_COLUMNS
from tests.helpers import one_error_line, run_cli

runner = CliRunner()

COMMANDS = (
    ["simulate"], ["road"], ["demo"], ["controllers"], ["run"], ["resume"], ["status"],
    ["table"], ["query"], ["report"], ["plot", "trace"], ["plot", "snapshots"],
    ["plot", "compare"], ["plot", "campaign"], ["analyze", "stability"], ["bench", "plant"],
    ["bench", "mpc"], ["bench", "store"],
)


@pytest.mark.parametrize(
    "args, start",
    [
        (["simulate", "--scenario", "s7"], "Error: --scenario must be one of s1, s2, s3 (got 's7')"),
        (["simulate", "--speed", "-3"], "Error: --speed scenario v_ref_mps must be in (0, 60]"),
        (["simulate", "--speed", "0"], "Error: --speed scenario v_ref_mps must be in (0, 60]"),
        (["simulate", "--speed", "nan"], "Error: --speed scenario v_ref_mps must be in"),
        (["simulate", "--speed", "fast"], "Error: --speed must be a number (got 'fast')"),
        (["simulate", "--speed", "300"], "Error: --speed scenario v_ref_mps must be in (0, 60]"),
        (["simulate", "--ice", "rear:995:10"], "Error: --ice ice patch rear at 995-1005 m is not"),
        (["simulate", "--ice", "rear:415"], "Error: --ice bad ice patch 'rear:415'"),
        (["simulate", "--ice", "roof:415:10"], "Error: --ice bad ice patch 'roof:415:10': axle"),
        (["simulate", "--ice", "rear:abc:10"], "Error: --ice bad ice patch 'rear:abc:10'"),
        (["simulate", "--ice", "rear:415:-2"], "Error: --ice bad ice patch 'rear:415:-2'"),
        (["simulate", *["--ice", "rear:415:1"] * 9], "Error: --ice takes at most 8 ice patches"),
        (["simulate", "--controller", "pid"], "Error: --controller unknown controller 'pid'; available: esc, mpc"),
        (["simulate", "--no-ice", "--ice", "rear:415:10"], "Error: --no-ice cannot be combined"),
        (["simulate", "--trace", "run.csv"], "Error: --trace must end in .parquet"),
        (["simulate", "--trace-every", "0"], "Error: --trace-every must be >= 1 (got 0)"),
        (["simulate", "--option", "W_e"], "Error: --option must be KEY=VALUE (got 'W_e')"),
        (["simulate", "--option", "W_e=1", "--option", "W_e=2"], "Error: --option gives W_e twice"),
        (["simulate", "--option", "nope=1"], "Error: --option nope: unknown option of controller 'esc'"),
        (["simulate", "--vehicle", "C_r=abc"], "Error: --vehicle vehicle C_r must be a number"),
        (["simulate", "--vehicle", "wings=2"], "Error: --vehicle vehicle wings is not a vehicle field"),
        (["simulate", "--vehicle-preset", "lc600"], "Error: --vehicle-preset vehicle preset must be"),
        (["simulate", "--base-mu", "3"], "Error: --base-mu FrictionMap base_mu must be in (0, 1.5]"),
        (["simulate", "--ice-mu", "0", "--no-ice"], "Error: --ice-mu IcePatch mu must be in (0, 1.5]"),
        (["road", "--plot", "road.pdf"], "Error: --plot must end in .png or .svg"),
        (["road", "--ice", "front:-5:10"], "Error: --ice ice patch front at -5-5 m is not on the road"),
        (["demo", "--jobs", "0"], "Error: --jobs must be >= 1 (got 0)"),
        (["run", "nope.toml"], "Error: nope.toml: no such file"),
        (["resume", "nowhere"], "Error: FOLDER is not a directory (got 'nowhere')"),
        (["status", "nowhere"], "Error: FOLDER is not a directory (got 'nowhere')"),
        (["table", ".", "--format", "xls"], "Error: --format must be one of text, md, csv, json (got 'xls')"),
        (["table", "."], "Error: . is not a campaign folder (no manifest.json)"),
        (["query", ".", "SELECT 1", "--format", "md"], "Error: --format must be one of text, csv, json"),
        (["controllers", "--jsn"], "Error: No such option: --jsn"),
        (["plot", "trace", "missing.parquet"], "Error: TRACE is not a .parquet file (got 'missing.parquet')"),
        (["plot", "snapshots", "missing.parquet"], "Error: TRACE is not a .parquet file"),
        (["plot", "compare", "missing.parquet"], "Error: TRACE is not a .parquet file"),
        (["plot", "campaign", ".", "--format", "pdf"], "Error: --format must be png, svg or png,svg"),
        (["analyze", "stability", "missing.parquet"], "Error: TRACE is not a .parquet file"),
        (["report", ".", "--outliers", "-1"], "Error: --outliers must be >= 0 (got -1)"),
        (["bench", "plant", "--seconds", "0"], "Error: --seconds must be >= 0.1 (got 0)"),
        (["bench", "mpc", "--speed", "90"], "Error: --speed must be <= 40 (got 90)"),
        (["bench", "store", "0"], "Error: N must be >= 1 (got 0)"),
    ],
)
def test_bad_input_is_one_line_exit_2(args, start):
    one_error_line(run_cli(*args), start)


def test_other_car_options_are_checked_in_any_scenario():
    for kind in ("s2", "s3"):  # an oncoming car may drive on any scenario's road
        line = one_error_line(run_cli("simulate", "--scenario", kind, "--other-brake", "2"),
                              "Error: --other-brake ")
        assert "brake_level must be in [0, 1]" in line


@pytest.mark.parametrize("args, start", [
    (["simulate", "--qqq"], "Error: No such option: --qqq (see 'drifteval simulate --help')"),
    (["simulate", "--ice"], "Error: Option '--ice' requires an argument"),
    (["table"], "Error: FOLDER is missing (see 'drifteval table --help')"),
    (["query", "."], "Error: SQL is missing (see 'drifteval query --help')"),
    (["plot", "nothing"], "Error: No such command 'nothing' (see 'drifteval plot --help')"),
    (["table", ".", "extra"], "Error: Got unexpected extra argument(s) (extra)"),
])
def test_unknown_options_and_missing_arguments_are_one_line(args, start):
    one_error_line(run_cli(*args), start)


def test_plot_trace_rejects_a_non_trace_file(tmp_path):
    bogus = tmp_path / "x.parquet"
    bogus.write_text("not parquet")
    line = one_error_line(run_cli("plot", "trace", bogus, "-o", tmp_path / "x.png"),
                          f"Error: TRACE '{bogus}' is not a drifteval trace")
    assert not (tmp_path / "x.png").exists() and line


def make_broken(scenario, **options):
    """A plugin controller whose first step raises: its run ends with status 'error'."""
    from drifteval.control.esc import make_esc

    esc = make_esc(scenario, **options)

    class Broken:
        name = "broken"
        init, summary = esc.init, esc.summary

        def step(self, state, meas):
            raise RuntimeError("no grip in this code")

    return Broken()


def test_simulate_exits_3_for_a_run_that_does_not_end_ok():
    result = runner.invoke(app, ["simulate", "--controller", "test_cli:make_broken", "--json"])
    assert result.exit_code == 3, result.output
    row = json.loads(result.stdout)
    assert row["status"] == "error" and row["controller"] == "test_cli:make_broken"


@pytest.mark.slow
def test_simulate_json_trace_and_plot(tmp_path):
    trace = tmp_path / "run.parquet"
    result = runner.invoke(app, ["simulate", "--scenario", "s2", "--controller", "esc",
                                 "--speed", "25", "--ice", "rear:415:10", "--ice", "both:600:8",
                                 "--trace", str(trace), "--json"])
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

    # the table form: title, one row per metric, status line
    result = runner.invoke(app, ["simulate", "--speed", "25", "--ice", "rear:415:10",
                                 "--ice-mu", "0.15", "--base-mu", "0.45"])
    assert result.exit_code == 0, result.output
    lines = result.stdout.splitlines()
    assert lines[0] == "esc on S2 at 25 m/s, ice: rear:415:10"
    assert lines[1].split() == ["metric", "value"] and lines[-1].startswith("ok: ")
    assert any(line.split()[:2] == ["departed", "no"] for line in lines)


@pytest.mark.slow
def test_road_describes_and_plots(tmp_path):
    png = tmp_path / "road.png"
    result = runner.invoke(app, ["road", "--plot", str(png)])
    assert result.exit_code == 0, result.output
    assert "R_min = 198 m" in result.stdout and "rear axle" in result.stdout
    assert "left-hand arc R = 198 m" in result.stdout or "right-hand arc R = 198 m" in result.stdout
    assert png.stat().st_size > 10_000


@pytest.mark.parametrize("columns", ["80", "120"])
def test_help_texts_flow_and_show_no_bool_metavar(columns):
    for args in ([], *COMMANDS, ["plot"], ["analyze"], ["bench"]):
        result = runner.invoke(app, [*args, "--help"], env={"COLUMNS": columns})
        assert result.exit_code == 0, (args, result.output)
        assert "<bool>" not in result.stdout, args
    top = runner.invoke(app, ["--help"], env={"COLUMNS": columns}).stdout
    assert "campaigns" in top and "plot a trace" not in top
    sim = runner.invoke(app, ["simulate", "--help"], env={"COLUMNS": columns}).stdout
    assert "AXLE:START_M:LENGTH_M" in sim and "(default 0.25)" in sim  # OtherVehicle's default
    run = runner.invoke(app, ["run", "--help"], env={"COLUMNS": columns}).stdout
    assert "[campaign]" in run  # brackets are shown, not read as markup


def test_help_paragraphs_are_single_lines():
    """Typer's rich help keeps a docstring's line breaks: every paragraph must be one line, so
    that it flows to the terminal's width (no "... or, in S3, at" / "a collision")."""
    import typer

    def walk(command):
        yield command
        for sub in getattr(command, "commands", {}).values():
            yield from walk(sub)

    for command in walk(typer.main.get_command(app)):
        texts = [command.help or ""] + [getattr(p, "help", None) or "" for p in command.params]
        for text in texts:
            assert all("\n" not in paragraph for paragraph in text.split("\n\n")), text


def test_the_report_default_is_the_report_module_s():
    import inspect

    from drifteval.cli.analyze import report_cmd
    from drifteval.pages.report import N_OUTLIERS

    assert inspect.signature(report_cmd).parameters["outliers"].default == N_OUTLIERS


def test_study_commands_refuse_bad_input_in_one_line(tmp_path):
    empty = tmp_path / "not-a-campaign"
    empty.mkdir()
    bad_spec = tmp_path / "cal.toml"
    bad_spec.write_text("[calibration]\nname = 3\n")
    for args in (["sensitivity", str(empty)], ["calibrate", str(tmp_path / "missing.toml")],
                 ["calibrate", str(bad_spec)], ["sensitivity", str(empty), "--top", "0"]):
        result = runner.invoke(app, args)
        lines = result.stderr.strip().splitlines()
        assert result.exit_code == 2, (args, result.output)
        assert len(lines) == 1 and lines[0].startswith("Error: "), (args, result.stderr)


@pytest.mark.parametrize("args, words", [
    (["--vehicle", "zz=1"], "--vehicle vehicle zz is not a vehicle field"),
    (["--vehicle", "steer_rate_limit_radps=-1"], "steer_rate_limit_radps must be > 0"),
    (["--option", "plan_x=1"], "--option plan_x is not an MPC option; allowed: N, dt_s"),
    (["--option", "plan_steer_rate=maybe"], "plan_steer_rate: must be true or false"),
])
def test_bench_mpc_refuses_a_bad_car_or_option_in_one_line(args, words):
    result = runner.invoke(app, ["bench", "mpc", "--no-tight", "--no-s1", "--no-compile-times",
                                 *args])
    assert result.exit_code == 2 and words in result.output, result.output
    assert "Traceback" not in result.output
