"""Smaller faults, each a property of the fixed tool: ``query --format json`` gives every DuckDB
type a JSON form and keeps inf and nan apart from NULL; a second Ctrl-C while a launch writes
its tables still ends with the tables, exit code 130 and one line; a plugin that calls
sys.exit in an in-process campaign is an ``error`` row; a run timeout of a microsecond gives
``timeout`` rows; an output path the OS refuses (a name too long, a file in the way, a folder
that cannot be written) is one line naming the path and the reason; a factory that exits with
the scenario as its code is one bounded line. Runs are ESC on 150 m (about a second each)."""

import builtins
import errno
import json
import math
import os
import signal
import subprocess
import sys
import time as clock
import uuid
from datetime import date, datetime, time, timedelta, timezone
from decimal import Decimal
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest

from drifteval._io import atomic_write, json_exact, json_safe
from drifteval.campaign.store import CampaignStore
from drifteval.control.registry import CONTROLLERS
from tests.test_campaign_runs import DRIFTEVAL, rows, run_cli, write_spec

LONG = "a" * 300  # one name longer than the 255 bytes a file system allows


def one_error_line(result, start: str = "Error: ", *, after_log: bool = False) -> str:
    """The error line of a command that failed as bad input (exit code 2): its only stderr line
    (``after_log``: the last one, after a launch's log lines)."""
    assert result.exit_code == 2, result.output
    lines = result.stderr.strip().splitlines()
    errors = [line for line in lines if line.startswith("Error: ")]
    assert len(errors) == 1 and lines[-1] == errors[0], result.stderr
    assert errors[0].startswith(start) and (after_log or len(lines) == 1), result.stderr
    assert "Traceback" not in result.output
    return errors[0]


@pytest.fixture(scope="module")
def folder(tmp_path_factory) -> Path:
    """A finished campaign of one ESC run, with its trace."""
    tmp = tmp_path_factory.mktemp("small")
    spec = write_spec(tmp / "c.toml", sets=1, speeds=(20,))
    result = run_cli("run", spec, "--results", tmp / "r", "--jobs", 1)
    assert result.exit_code == 0, result.output
    return tmp / "r" / "c"


# -- 1. query --format json: every DuckDB type; inf and nan apart from NULL ------------------------


def test_json_exact_gives_every_value_its_documented_form():
    value = {
        "nonfinite": [math.inf, -math.inf, math.nan, np.float32("nan"), Decimal("NaN")],
        "missing": [None, pd.NA, pd.NaT, np.datetime64("NaT")],
        "numbers": [np.int8(-3), np.uint64(7), np.bool_(True), Decimal("1.25"),
                    Decimal("12345678901234567890")],
        "list": np.ma.MaskedArray([1.5, 2.0, 3.0], mask=[False, True, False]),
        "nested": np.array([np.array([1, 2]), np.array([3])], dtype=object),
        "blob": bytearray(b"\xaa\x00"),
        "uuid": uuid.UUID("12345678-1234-5678-1234-567812345678"),
        "when": [date(2024, 1, 2), time(12, 34, 56, 500000),
                 datetime(2024, 1, 2, 3, 4, 5, tzinfo=timezone.utc),
                 pd.Timestamp("2024-01-02 03:04:05.123456789")],
        "interval": [pd.Timedelta("33 days 04:00:00"), -timedelta(days=1, seconds=0.5),
                     np.timedelta64(90, "m")],
        "map": {1: "one", (2, 3): "pair"},
    }
    out = json_exact(value)
    assert out == {
        "nonfinite": ["inf", "-inf", "nan", "nan", "nan"],
        "missing": [None, None, None, None],
        "numbers": [-3, 7, True, 1.25, 12345678901234567890],
        "list": [1.5, None, 3.0],
        "nested": [[1, 2], [3]],
        "blob": "qgA=",
        "uuid": "12345678-1234-5678-1234-567812345678",
        "when": ["2024-01-02", "12:34:56.500000", "2024-01-02T03:04:05+00:00",
                 "2024-01-02T03:04:05.123456789"],
        "interval": ["P33DT4H0M0S", "-P1DT0H0M0.5S", "P0DT1H30M0S"],
        "map": {"1": "one", "[2, 3]": "pair"},
    }
    json.dumps(out, allow_nan=False)  # raises on anything JSON does not have
    # stored metadata keeps its convention (a non-finite float is null) with the same types
    safe = json_safe(value)
    assert safe["nonfinite"] == [None] * 5 and safe["blob"] == "qgA=" and safe["list"][1] is None
    json.dumps(safe, allow_nan=False)


# every type below was a traceback (TypeError: ... is not JSON serializable) in --format json
TYPES_SQL = ("SELECT [1, NULL, 3] AS l, '\\xAA\\x00'::BLOB AS b, "
             "'12345678-1234-5678-1234-567812345678'::UUID AS u, "
             "INTERVAL '1 month 3 days 4 hours' AS i, TIME '12:34:56' AS t, "
             "TIMESTAMP '2024-01-02 03:04:05' AS ts, 1.25::DECIMAL(10, 2) AS d, "
             "{'a': 1, 'b': [1.5, 2.5]} AS s, MAP {'k': 1, 'j': NULL} AS m, "
             "[{'x': 1}] AS ls, [[1, 2], [3]] AS ll")


def test_query_json_gives_lists_blobs_uuids_intervals_and_times_a_json_form(folder):
    result = run_cli("query", folder, TYPES_SQL, "--format", "json")
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout) == [{
        "l": [1, None, 3], "b": "qgA=", "u": "12345678-1234-5678-1234-567812345678",
        "i": "P1M3DT4H",  # its month kept (tests/test_query_formats.py has every form)
        "t": "12:34:56", "ts": "2024-01-02T03:04:05", "d": 1.25,
        "s": {"a": 1, "b": [1.5, 2.5]}, "m": {"k": 1, "j": None}, "ls": [{"x": 1}],
        "ll": [[1, 2], [3]]}]
    for fmt in ("csv", "text"):  # and the other formats print them
        result = run_cli("query", folder, TYPES_SQL, "--format", fmt)
        assert result.exit_code == 0, result.output
        assert result.stdout.splitlines()[0].split(",")[0].split()[0] == "l"


def test_query_json_keeps_inf_and_nan_apart_from_null(folder):
    # needs the query's frame to keep NULL apart from NaN (campaign/query.py) and format_frame
    # to use json_exact for queries
    sql = ("SELECT k, x, 'inf'::DOUBLE AS p, '-inf'::FLOAT AS n, [1.5, 'nan'::DOUBLE, NULL] AS l, "
           "DATE '2024-01-02' AS dt FROM (VALUES (1, 'nan'::DOUBLE), (2, NULL)) t(k, x) ORDER BY k")
    result = run_cli("query", folder, sql, "--format", "json")
    assert result.exit_code == 0, result.output
    common = {"p": "inf", "n": "-inf", "l": [1.5, "nan", None], "dt": "2024-01-02"}
    assert json.loads(result.stdout) == [{"k": 1, "x": "nan", **common},
                                         {"k": 2, "x": None, **common}]
    # a run's metrics: a number, or null where the run has none
    got = json.loads(run_cli("query", folder, "SELECT max_abs_lat_err_m AS m, NULL::DOUBLE AS z "
                                              "FROM runs", "--format", "json").stdout)
    assert isinstance(got[0]["m"], float) and got[0]["z"] is None
    # the summary table's missing medians stay null (a median over no runs is SQL NULL)
    table = json.loads(run_cli("table", folder, "--format", "json").stdout)
    assert all(isinstance(r["median_max_abs_lat_err_m"], float) for r in table)


# -- 2. a second Ctrl-C while the tables are written -----------------------------------------------


def test_defer_interrupts_notes_a_ctrl_c_and_gives_the_handler_back():
    from drifteval.campaign.pool import _StopRequest, defer_interrupts

    before = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with defer_interrupts() as held:
            os.kill(os.getpid(), signal.SIGINT)
            for _ in range(10_000):  # the handler runs at a bytecode boundary
                pass
        assert held.requested
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
        # the pool's own handler, once it stops its workers: noted, not raised
        stop = _StopRequest()
        stop.stopping = True
        os.kill(os.getpid(), signal.SIGINT)
        for _ in range(10_000):
            pass
        stop.restore()
        assert stop.requested
    finally:
        signal.signal(signal.SIGINT, before)


# The launcher of the test below: Python's Ctrl-C handler (the suite may run with SIGINT ignored,
# tests/test_campaign_runs.py), and the summary's DuckDB work held open until the test says so:
# it touches WAITING once its tables' connection is open, then runs DuckDB queries (about 50 ms
# each: the second SIGINT lands in one, as in the query of a large campaign's summary) until
# SENT (the test sent it) and a little longer. A Python UDF would not do: DuckDB drops a
# KeyboardInterrupt raised inside one.
LAUNCHER = """
import signal, sys, time
from pathlib import Path
signal.signal(signal.SIGINT, signal.default_int_handler)
import drifteval.campaign.aggregate as aggregate
waiting, sent = Path(sys.argv.pop(1)), Path(sys.argv.pop(1))
connect = aggregate._connect

def held_connect(**tables):
    con = connect(**tables)
    if not waiting.exists():
        waiting.touch()
        t_end = None
        while t_end is None or time.monotonic() < t_end:
            con.execute("SELECT count(*) FROM range(20000000) t(x) WHERE x % 7 = 3").fetchall()
            if t_end is None and sent.exists():
                t_end = time.monotonic() + 0.5
    return con

aggregate._connect = held_connect
from drifteval.cli import main
main()
"""


@pytest.mark.parametrize("jobs", [2, 1])
def test_a_second_ctrl_c_while_the_tables_are_written_still_writes_them(tmp_path, jobs):
    # needs launch() to write the tables under pool.defer_interrupts (campaign/launch.py)
    spec = write_spec(tmp_path / "c.toml", sets=8, distance_m=300)  # 16 ESC runs
    res, waiting, sent = tmp_path / "results", tmp_path / "waiting", tmp_path / "sent"
    proc = subprocess.Popen([sys.executable, "-c", LAUNCHER, str(waiting), str(sent), "run",
                             str(spec), "--results", str(res), "--jobs", str(jobs)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        store = CampaignStore(res / "c")
        for wait_for in (lambda: store.runs_dir.is_dir() and any(store.runs_dir.iterdir()),
                         waiting.exists):
            t_end = clock.monotonic() + 180.0
            while not wait_for():
                assert proc.poll() is None, proc.communicate()
                assert clock.monotonic() < t_end, "the launch did not get there"
                clock.sleep(0.02)
            proc.send_signal(signal.SIGINT)  # first: a run is stored; second: the tables
        sent.touch()
        out, err = proc.communicate(timeout=120)
    finally:
        proc.kill()
    done = store.done_ids()
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "Exception" not in err
    assert err.splitlines()[-1] == (f"interrupted: {len(done)} runs done of 16, resume with: "
                                    f"drifteval resume {res / 'c'}")
    summary = pq.read_table(store.tables_dir / "summary.parquet").to_pandas()
    assert summary.n_done.sum() == len(done) < 16 and summary.n_expected.sum() == 16
    assert (store.tables_dir / "summary.md").read_text().startswith("**c: Table I")
    assert not store.lock_path.exists() and not list(store.folder.rglob(".*.tmp"))
    for run_id in done:  # every stored run is whole
        assert pq.read_table(store.run_path(run_id)).num_rows == 1


# -- 3. a plugin that calls sys.exit, --jobs 1 -----------------------------------------------------


class _ExitInStep:
    """ESC whose second step calls sys.exit(9)."""

    def __init__(self, inner) -> None:
        self.inner, self.name, self.n = inner, inner.name, 0

    def init(self, scenario):
        return self.inner.init(scenario)

    def step(self, state, meas):
        self.n += 1
        if self.n == 2:
            sys.exit(9)
        return self.inner.step(state, meas)

    def summary(self, state):
        return self.inner.summary(state)


def make_exit_in_step(scenario=None, **options):
    from drifteval.control.esc import make_esc

    return _ExitInStep(make_esc(scenario, **options))


def make_exit_at_25(scenario=None, **options):
    """ESC, except that its factory calls sys.exit with the scenario at 25 m/s (after the
    spec's check, which builds it at the first speed)."""
    from drifteval.control.esc import make_esc

    if scenario is not None and scenario.v_ref_mps == 25.0:
        sys.exit(scenario)
    return make_esc(scenario, **options)


def test_a_plugin_that_calls_sys_exit_is_an_error_row_and_the_campaign_goes_on(tmp_path,
                                                                              monkeypatch):
    # the step's SystemExit: needs run_task to catch it (campaign/runner.py)
    monkeypatch.setitem(CONTROLLERS, "exit_in_step", f"{__name__}:make_exit_in_step")
    monkeypatch.setitem(CONTROLLERS, "exit_at_25", f"{__name__}:make_exit_at_25")
    spec = write_spec(tmp_path / "c.toml", sets=1, speeds=(20, 25),
                      controllers=("exit_in_step", "exit_at_25", "esc"))
    result = run_cli("run", spec, "--results", tmp_path / "r", "--jobs", 1)
    assert result.exit_code == 0, result.output  # the campaign went on
    frame = rows(tmp_path / "r" / "c").set_index(["controller", "v_ref_mps"])
    assert len(frame) == 6
    for speed in (20.0, 25.0):
        row = frame.loc[("exit_in_step", speed)]
        assert row.status == "error"
        assert row.message.startswith("SystemExit: 9 (at test_small_fixes.py:")
        assert row.message.endswith("in step)")
        assert frame.loc[("esc", speed), "status"] == "ok"
    assert frame.loc[("exit_at_25", 20.0), "status"] == "ok"
    row = frame.loc[("exit_at_25", 25.0)]
    assert row.status == "error" and "raised SystemExit: <Scenario object>" in row.message
    assert len(row.message) < 400
    assert "3 lost runs left out (error without metrics 3)" in result.stdout


# -- 4. a run timeout of a microsecond -------------------------------------------------------------


def test_a_run_timeout_of_a_microsecond_gives_timeout_rows(tmp_path):
    # ESC runs in one batch and host-side runs one task each: an alarm per task, each due at once
    spec = write_spec(tmp_path / "c.toml", sets=2, speeds=(20,),
                      controllers=("esc", "tests.fault_plugins:make_host_esc"))
    res = tmp_path / "r"
    proc = subprocess.run([*DRIFTEVAL, "run", str(spec), "--results", str(res), "--jobs", "1",
                           "--run-timeout", "0.000001"], capture_output=True, text=True,
                          timeout=300, cwd=Path(__file__).resolve().parents[1])
    assert proc.returncode == 0, (proc.returncode, proc.stderr[-2000:])  # was 142: SIGALRM
    frame = rows(res / "c")
    assert len(frame) == 4 and (frame.status == "timeout").all(), list(frame.message)
    assert frame.message.str.startswith("no result within the ").all()
    assert (res / "c" / "tables" / "summary.parquet").exists()


def test_the_alarm_raises_only_inside_the_task(monkeypatch):
    from drifteval.campaign.pool import inline

    previous = signal.signal(signal.SIGALRM, signal.SIG_IGN)  # the alarm _raise_timeout re-arms
    alarm = inline._Alarm.__new__(inline._Alarm)  # its handler, without installing it
    alarm.fired = False
    try:
        alarm._handler(signal.SIGALRM, sys._getframe())  # a late alarm here: nothing raised
        assert not alarm.fired
        monkeypatch.setattr(inline, "run_task", lambda task, worker=False: alarm._handler(
            signal.SIGALRM, sys._getframe()))  # an alarm in the middle of a run
        with pytest.raises(inline.RunTimeout):
            inline._in_limit([])
        assert alarm.fired
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


def test_a_timeout_the_task_turned_into_an_error_is_still_a_timeout(monkeypatch):
    """JAX re-raises what interrupts a trace or a compilation as an error of its own: the
    task then returns error rows past its limit, which are a timeout, not its results."""
    import time

    from drifteval.campaign.pool import inline

    def swallowing(task, worker=False):
        t0 = time.perf_counter()
        while time.perf_counter() - t0 < 0.3:
            try:
                time.sleep(0.01)
            except inline.RunTimeout:  # as if converted: the task goes on and returns
                pass
        return ["its own result"]

    monkeypatch.setattr(inline, "run_task", swallowing)
    alarm = inline._Alarm()
    try:
        with pytest.raises(inline.RunTimeout):
            alarm.run([], 0.01)
        assert alarm.run([], 5.0) == ["its own result"]  # within its limit: its own result
    finally:
        alarm.close()


def test_a_process_is_prepared_before_its_first_limit_is_armed(monkeypatch, tmp_path):
    """A limit that interrupts the first run's imports half-way broke JAX for the rest of the
    process ("Dialect namespace 'mhlo' is already registered" in every later run): the runners
    import the simulator and JAX's lowering machinery before they arm a limit."""
    from drifteval.campaign.pool import inline, remote
    from drifteval.campaign.pool.signals import _StopRequest

    code = ("import sys; from drifteval.campaign.runner import prepare_process; prepare_process();"
            "print(all(m in sys.modules for m in ('jaxlib.mlir.dialects.mhlo',"
            " 'drifteval.sim.closed_loop')))")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=120, cwd=Path(__file__).resolve().parents[1])
    assert proc.stdout.strip() == "True", proc.stderr[-1000:]
    events = []
    monkeypatch.setattr(inline, "prepare_process", lambda: events.append("prepare"))
    monkeypatch.setattr(remote, "prepare_process", lambda: events.append("prepare"))
    monkeypatch.setattr(inline._Alarm, "run", lambda self, task, limit: events.append("run") or [])
    monkeypatch.setattr(remote, "run_task", lambda task, worker=False: events.append("run") or [])
    monkeypatch.setattr(inline, "Tasks", lambda specs: [["a task"]])
    stop = _StopRequest()
    try:
        inline.InlineRunner(5.0, stop).run([], lambda *a: None)
    finally:
        stop.restore()
    assert events == ["prepare", "run"]
    events.clear()
    remote.run_task_remotely(["a run"], {}, run_timeout_s=5.0)
    assert events == ["prepare", "run"]


# -- 5. output paths the OS refuses ----------------------------------------------------------------


@pytest.fixture
def read_only(tmp_path, monkeypatch) -> Path:
    """A folder nothing can be written in (as for a user without the right; root ignores the
    mode bits, so the refusal is the OS's error raised by the calls that create files)."""
    folder = tmp_path / "ro"
    folder.mkdir()

    def inside(path) -> bool:
        try:
            return folder in Path(os.fsdecode(path)).absolute().parents
        except TypeError:  # a file descriptor
            return False

    def refuse(path):
        raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), os.fsdecode(path))

    real_open, real_os_open, real_mkdir = builtins.open, os.open, os.mkdir

    def guarded_open(file, mode="r", *args, **kwargs):
        if inside(file) and any(c in mode for c in "wax+"):
            refuse(file)
        return real_open(file, mode, *args, **kwargs)

    def guarded_os_open(path, flags, *args, **kwargs):
        if inside(path) and flags & (os.O_WRONLY | os.O_RDWR | os.O_CREAT):
            refuse(path)
        return real_os_open(path, flags, *args, **kwargs)

    def guarded_mkdir(path, *args, **kwargs):
        if inside(path):
            refuse(path)
        return real_mkdir(path, *args, **kwargs)

    monkeypatch.setattr(builtins, "open", guarded_open)
    monkeypatch.setattr(os, "open", guarded_os_open)
    monkeypatch.setattr(os, "mkdir", guarded_mkdir)
    return folder


def test_an_output_name_too_long_is_one_line_before_any_work(folder, tmp_path):
    trace = next((folder / "traces").glob("*.parquet"))
    for args, option in (
        (["report", folder, "-o", tmp_path / f"{LONG}.html"], "--output"),
        (["plot", "campaign", folder, "-o", tmp_path / LONG / "figures"], "--output"),
        (["plot", "trace", trace, "-o", tmp_path / f"{LONG}.png"], "--output"),
        (["analyze", "stability", trace, "-o", tmp_path / f"{LONG}.parquet"], "--output"),
        (["simulate", "--trace", tmp_path / f"{LONG}.parquet"], "--trace"),
        (["calibrate", "nope.toml", "--results", tmp_path / LONG], "--results"),
    ):
        line = one_error_line(run_cli(*args), f"Error: {option} cannot be written: File name "
                                              f"too long (a name of ")
        assert "bytes, 255 allowed, in '" in line and LONG in line
    assert list(tmp_path.iterdir()) == []


def test_a_results_folder_or_campaign_name_too_long_is_one_line(tmp_path):
    spec = write_spec(tmp_path / "c.toml")
    line = one_error_line(run_cli("run", spec, "--results", tmp_path / LONG))
    assert line.startswith("Error: --results cannot be written: File name too long (a name of "
                           "300 bytes, 255 allowed, in '") and LONG in line
    spec = write_spec(tmp_path / "long.toml", name=LONG)
    line = one_error_line(run_cli("run", spec, "--results", tmp_path / "r"))
    assert "[campaign].name: must be a folder name" in line and "(at most 100" in line
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.toml", "long.toml"]


def test_a_derived_name_too_long_is_one_line(folder, tmp_path):
    # the page's name fits, the folder of its figures beside it (<stem>_files) does not
    page = tmp_path / f"{'b' * 250}.html"
    line = one_error_line(run_cli("report", folder, "-o", page))
    files = tmp_path / f"{'b' * 250}_files"
    assert line == f"Error: --output cannot write {files}: File name too long"


def test_an_output_folder_in_the_way_or_not_writable_is_one_line(folder, tmp_path, read_only):
    trace = next((folder / "traces").glob("*.parquet"))
    afile = tmp_path / "afile"
    afile.write_text("x")
    for args, expected in (
        (["plot", "trace", trace, "-o", afile / "x.png"],
         f"Error: --output cannot write {afile / 'x.png'}: {afile} is a file, not a folder"),
        (["analyze", "stability", trace, "-o", afile / "x.parquet"],
         f"Error: --output cannot write {afile / 'x.parquet'}: {afile} is a file, not a folder"),
        (["plot", "campaign", folder, "-o", afile / "figures"],
         f"Error: --output cannot write {afile / 'figures'}: Not a directory"),
        (["report", folder, "-o", read_only / "report.html"],
         f"Error: --output cannot write {read_only / 'report_files'}: Permission denied"),
        (["report", folder, "-o", read_only / "report.html", "--no-trace-figures"],
         f"Error: --output cannot write {read_only / 'report.html'}: Permission denied; what "
         f"was stored before is unchanged"),
        (["plot", "trace", trace, "-o", read_only / "x.png"],
         f"Error: --output cannot write {read_only / 'x.png'}: Permission denied"),
        (["plot", "campaign", folder, "-o", read_only / "figures"],
         f"Error: --output cannot write {read_only / 'figures'}: Permission denied"),
    ):
        assert one_error_line(run_cli(*args)) == expected
    assert afile.read_text() == "x" and list(read_only.iterdir()) == []


def test_a_file_name_of_255_bytes_is_written(tmp_path):
    # its temporary file's name is cut short to fit
    path = atomic_write(tmp_path / ("c" * 255), lambda f: f.write(b"data"))
    assert path.read_bytes() == b"data" and [p.name for p in tmp_path.iterdir()] == ["c" * 255]


# -- 6. a factory that exits with the scenario -----------------------------------------------------


def test_a_factory_that_exits_with_the_scenario_is_one_bounded_line(tmp_path):
    spec = write_spec(tmp_path / "c.toml", controllers=("sys:exit",))
    line = one_error_line(run_cli("run", spec, "--results", tmp_path / "r"), after_log=True)
    assert line.endswith("controller 'sys:exit': factory sys:exit raised SystemExit: "
                         "<Scenario object>")
    assert len(line) < 300 and not (tmp_path / "r").exists()
    line = one_error_line(run_cli("simulate", "--controller", "sys:exit"))
    assert line == ("Error: --controller controller 'sys:exit': factory sys:exit raised "
                    "SystemExit: <Scenario object>")
