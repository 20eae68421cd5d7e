"""What controllers report lives in their own namespace and cannot corrupt the harness's columns
(drifteval.control.reports); the store refuses a row whose column would change its type and
never leaves a folder its readers cannot read (drifteval.campaign.store.CampaignSchema).

The plugin here is the ESC as a host controller whose summary and info the tests choose
(``PLAN``); runs go through the real CLI with ``--jobs 1`` (in-process), so the plugin is this
module, registered in the controller table as the other plugin tests do."""

from __future__ import annotations

import json
import math
import os

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from drifteval.campaign.store import CampaignSchema, CampaignStore, run_schema
from drifteval.cli import app
from drifteval.control import reports
from drifteval.sim import closed_loop, outcome
from drifteval.sim.metrics import METRIC_COLUMNS

runner = CliRunner()
PLAN: dict = {"summary": lambda n: {}, "info": {}, "namespace": None}
_RUNS = [0]


class Reporter:
    """The ESC, stepping on the host, reporting what ``PLAN`` says (``n``: the run's number in
    this process)."""

    name = "reporter"

    def __init__(self, inner) -> None:
        self.inner = inner
        if PLAN["namespace"] is not None:
            self.namespace = PLAN["namespace"]

    def init(self, scenario):
        _RUNS[0] += 1
        self.n = _RUNS[0]
        return self.inner.init(scenario)

    def step(self, state, meas):
        cmd, state, info = self.inner.step(state, meas)
        return cmd, state, {**info, **PLAN["info"]}

    def summary(self, state):
        return PLAN["summary"](self.n)


def make_reporter(scenario=None, **options):
    from drifteval.control.esc import make_esc

    return Reporter(make_esc(scenario, **options))


SPEC = """
[campaign]
name = "c"
seed = 3
[scenario]
kind = "s2"
distance_m = 60
[ice]
sets = {sets}
[grid]
controller = ["reporter"]
v_ref_mps = [20]
"""


@pytest.fixture
def plugin(monkeypatch, register_controller):
    # this very module (by the name pytest imported it as), so that PLAN is the tests' own
    register_controller("reporter", f"{__name__}:make_reporter")
    monkeypatch.setenv("DRIFTEVAL_COMPACT_MIN_FILES", "1000")  # keep one file per run
    monkeypatch.setitem(PLAN, "info", {})
    monkeypatch.setitem(PLAN, "namespace", None)
    _RUNS[0] = 0
    return PLAN


def _launch(tmp_path, sets=1, command="run"):
    spec = tmp_path / "c.toml"
    spec.write_text(SPEC.format(sets=sets))
    res = tmp_path / "results"
    args = ["run", str(spec)] if command == "run" else ["resume", str(res / "c")]
    result = runner.invoke(app, [*args, "--results", str(res), "--jobs", "1"]
                           if command == "run" else [*args, "--jobs", "1"])
    return result, res / "c"


def _rows(folder):
    return CampaignStore(folder).read_rows().to_pandas().sort_values("ice_set")


# -- the namespace -------------------------------------------------------------------------------


def test_a_summary_naming_harness_columns_lands_in_the_controllers_namespace(tmp_path, plugin):
    plugin["summary"] = lambda n: {"max_abs_lat_err_m": 123.0, "v_ref_mps": 99.0}
    result, folder = _launch(tmp_path)
    assert result.exit_code == 0, result.output
    row = _rows(folder).iloc[0]
    assert row["status"] == "ok" and row["v_ref_mps"] == 20.0
    assert row["max_abs_lat_err_m"] < 0.1  # the car's real error, not the plugin's 123 m
    assert row["ctl_max_abs_lat_err_m"] == 123.0 and row["ctl_v_ref_mps"] == 99.0
    out = runner.invoke(app, ["simulate", "--scenario", "s2", "--controller", "reporter",
                              "--speed", "20", "--json"])
    assert out.exit_code == 0, out.output
    metrics = json.loads(out.stdout)
    assert metrics["max_abs_lat_err_m"] < 5.0 and metrics["ctl_max_abs_lat_err_m"] == 123.0


def test_a_summary_naming_run_id_or_departed_stores_the_runs_and_resume_has_nothing_to_do(
        tmp_path, plugin):
    plugin["summary"] = lambda n: {"run_id": "someone else's", "departed": False}
    result, folder = _launch(tmp_path, sets=2)
    assert result.exit_code == 0, result.output
    rows = _rows(folder)
    assert len(rows) == 2 and set(rows["status"]) == {"ok"}
    assert all(len(i) == 16 for i in rows["run_id"]) and set(rows["ctl_run_id"]) == {
        "someone else's"}
    assert set(rows["ctl_departed"]) == {0.0} and rows["departed"].dtype == bool
    again, _ = _launch(tmp_path, sets=2, command="resume")
    assert again.exit_code == 0, again.output
    assert "2 done, 0 to run" in again.output and not CampaignStore(folder).quarantined_files()


def test_a_declared_namespace_keeps_prefixed_keys_and_prefixes_the_others(tmp_path, plugin):
    plugin["namespace"] = "rep"
    plugin["summary"] = lambda n: {"rep_gain": 2.0, "steps": 7}
    plugin["info"] = {"rep_u": 1.5, "t_s": -1.0}
    result, folder = _launch(tmp_path)
    assert result.exit_code == 0, result.output
    row = _rows(folder).iloc[0]
    assert row["rep_gain"] == 2.0 and row["rep_steps"] == 7.0
    trace = pq.read_table(CampaignStore(folder).trace_path(row["run_id"])).to_pandas()
    assert (trace["rep_u"] == 1.5).all() and (trace["rep_t_s"] == -1.0).all()
    assert trace["t_s"].iloc[0] == 0.0 and (trace["t_s"].diff().dropna() > 0).all()
    assert "esc_active" not in trace  # the inner ESC's keys are the plugin's: rep_esc_active
    assert "rep_esc_active" in trace


@pytest.mark.parametrize("summary, why", [
    ({"a b": 1.0}, "'a b' is not a valid column name"),
    ({"x": [1, 2]}, "has the value [1, 2] of type list"),
    ({"x": None}, "of type NoneType"),
    ({"x": {"y": 1}}, "of type dict"),
    ({"x": 10**400}, "of type int"),
    ({"gain": 1.0, "ctl_GAIN": 2.0}, "names the column 'ctl_GAIN' as the key 'gain' does"),
    ({"k" * 70: 1.0}, "characters (at most 64)"),
])
def test_a_summary_that_cannot_be_stored_is_an_error_row_naming_the_controller_and_key(
        tmp_path, plugin, summary, why):
    plugin["summary"] = lambda n: summary
    result, folder = _launch(tmp_path)
    assert result.exit_code == 0, result.output
    row = _rows(folder).iloc[0]
    assert row["status"] == "error" and row["message"].startswith("controller 'reporter': ")
    assert why in row["message"], row["message"]
    assert not any(c.startswith("ctl_") for c in row.index)
    assert math.isfinite(row["max_abs_lat_err_m"])  # the harness's metrics are kept


def test_an_info_value_that_is_not_a_number_is_an_error_row_and_the_trace_keeps_the_harness(
        tmp_path, plugin):
    plugin["summary"] = lambda n: {}
    plugin["info"] = {"label": "left"}
    result, folder = _launch(tmp_path)
    assert result.exit_code == 0, result.output
    row = _rows(folder).iloc[0]
    assert row["status"] == "error"
    assert "info key 'label' has the value 'left' of type str" in row["message"]
    trace = pq.read_table(CampaignStore(folder).trace_path(row["run_id"])).column_names
    assert "t_s" in trace and not any(c.startswith("ctl_") for c in trace)


def test_the_builtins_keep_the_names_of_their_columns():
    """No alias table: the ESC's row and trace columns (device and host paths) and the MPC's
    are named as before namespaces existed."""
    from drifteval.control.esc import INFO_KEYS, make_esc
    from drifteval.scenario.scenarios import make_scenario

    scenario = make_scenario("s2", 20.0, patches=(), distance_m=40.0)
    device = closed_loop.run(scenario, "esc")
    host = closed_loop.run(scenario, Reporter(make_esc(scenario)).inner)  # the same object
    wrapped = Reporter(make_esc(scenario))
    wrapped.namespace = ("esc", "lk", "cc")  # a wrapper declaring the ESC's namespaces
    for out in (device, host, closed_loop.run(scenario, wrapped)):
        assert set(INFO_KEYS) <= set(out.trace.columns), out.trace.columns
    for out in (device, host):
        assert {"esc_intervention_time_s", "esc_first_intervention_s_m"} <= set(out.metrics)
    assert {"lk_delta_ff_rad", "cc_force_N"} <= set(INFO_KEYS)
    assert reports.summary_columns(closed_loop._prepare(scenario, "mpc", 5, None, {})[1], {
        "mpc_fallbacks": 0, "mpc_solve_ms_median": 1.0}) == {"mpc_fallbacks": 0.0,
                                                             "mpc_solve_ms_median": 1.0}


@pytest.mark.parametrize("namespace, why", [
    ("max", "taken by the harness's own columns"), ("patch3", "taken by the harness"),
    ("My-Ns", "not a lower-case word"), (7, "not a lower-case word"),
    (("ok", "run"), "taken by the harness"),
])
def test_a_namespace_that_would_reach_harness_columns_is_refused(namespace, why):
    class C:
        name = "c"

    C.namespace = namespace
    with pytest.raises(reports.ReportError, match=why):
        reports.summary_columns(C(), {"x": 1.0})


# another car, a real loop and a car grid: the run row and trace with the most harness columns
EVERY_COLUMN_SPEC = """
[campaign]
name = "all"
seed = 1
[scenario]
kind = "s3"
distance_m = 40
[ice]
sets = 2
[grid]
controller = ["esc"]
v_ref_mps = [20]
[vehicle]
m = [1800, 1900]
[loop]
latency_s = 0.02
[loop.noise]
r_radps = 0.01
"""


@pytest.fixture(scope="module")
def template():
    """The runs of :data:`EVERY_COLUMN_SPEC` (4, one arm) and the result of its first, run for
    real once: the fuzz below stores its row with made-up summaries (no simulation per
    example), and its row and trace hold every column the harness writes for such a run."""
    from drifteval.campaign.expand import expand
    from drifteval.campaign.runner import run_one
    from drifteval.campaign.spec import parse_campaign

    spec = parse_campaign(EVERY_COLUMN_SPEC)
    runs = expand(spec)
    result = run_one(runs[0])
    assert result.row["status"] == "ok", result.row["message"]
    return spec, runs, result


def test_no_harness_column_starts_with_a_namespace_a_controller_may_use(template):
    """Every column of a real run's row and trace (:data:`EVERY_COLUMN_SPEC`), of the run
    schema, and of the rows of a design point, a grid point, a road and a lateral patch, starts
    with a reserved word: :data:`reports.RESERVED` is complete. The controller's own columns
    (its namespaces') are not the harness's."""
    from drifteval.campaign.runner import config_columns
    from drifteval.control.esc import ESCController

    _, runs, result = template
    trace = set(result.trace.columns)
    assert set(closed_loop.LOOP_COLUMNS) <= trace and {"other_X_m", "clearance_m"} <= trace
    controllers = set(reports.namespaces_of(ESCController))
    names = {n for n in set(result.row) | trace if n.split("_")[0] not in controllers}
    names |= set(config_columns(runs[0])) | set(run_schema(4).names) | set(METRIC_COLUMNS)
    names |= {"design_vehicle_m", "grid_point", "road_name", "road_hash", "patch0_side",
              "patch0_e_from_m", "patch0_e_to_m"}  # rows of other specs
    free = [n for n in names if not reports.reserved(n.split("_")[0])]
    assert not free


# -- the store: a column keeps its type ----------------------------------------------------------


def test_a_summary_key_that_changes_type_between_runs_is_refused_and_the_folder_stays_readable(
        tmp_path, plugin):
    plugin["summary"] = lambda n: {"mode": "drift" if n == 1 else 2.0, "gain": 1.0}
    result, folder = _launch(tmp_path, sets=3)
    assert result.exit_code == 0, result.output
    rows = _rows(folder)
    assert list(rows["status"]) == ["ok", "error", "error"]
    first = rows.iloc[0]["run_id"]
    assert rows.iloc[0]["ctl_mode"] == "drift" and rows["ctl_gain"].tolist() == [1.0] * 3
    assert "3 run(s) finished (2 failed)" in result.output  # the refusals are counted
    message = rows.iloc[1]["message"]
    assert message.startswith("controller 'reporter' of arm 'reporter': column 'ctl_mode' is "
                              f"double, the campaign's is string (fixed by run {first}")
    for args in (["query", str(folder), "SELECT count(*) AS n FROM runs"],
                 ["table", str(folder)], ["status", str(folder)]):
        out = runner.invoke(app, args)
        assert out.exit_code == 0, (args, out.output)
    again, _ = _launch(tmp_path, sets=3, command="resume")
    assert again.exit_code == 0 and "3 done, 0 to run" in again.output, again.output


def _write_conflicting_file(folder, run_id):
    """A run file of ``run_id`` as an older drifteval could write it: its ``ctl_mode`` is a
    number where the campaign's is a string, and one of its metrics a string."""
    store = CampaignStore(folder)
    path = store.run_path(run_id)
    table = pq.read_table(path)
    row = table.to_pylist()[0]
    row["ctl_mode"] = 5.0
    schema = pa.schema([f if f.name != "ctl_mode" else pa.field("ctl_mode", pa.float64())
                        for f in table.schema])
    os.utime(path)  # stored after the others
    pq.write_table(pa.Table.from_pylist([row], schema=schema), path)


def test_a_file_that_does_not_fit_is_skipped_by_readers_counted_by_status_and_rerun(
        tmp_path, plugin):
    plugin["summary"] = lambda n: {"mode": "drift"}
    result, folder = _launch(tmp_path, sets=2)
    assert result.exit_code == 0, result.output
    rows = _rows(folder)
    victim = rows.iloc[1]["run_id"]
    _write_conflicting_file(folder, victim)
    status = runner.invoke(app, ["status", str(folder)])
    assert status.exit_code == 0, status.output
    assert "1 damaged run file(s), 1 of them not fitting the campaign's columns" in status.output
    assert "1 of 2 runs done" in status.output
    out = runner.invoke(app, ["query", str(folder), "SELECT run_id FROM runs", "--format", "csv"])
    assert out.exit_code == 0 and victim not in out.stdout, out.output
    assert runner.invoke(app, ["report", str(folder), "-o", str(tmp_path / "r.html")]).exit_code == 0
    again, _ = _launch(tmp_path, sets=2, command="resume")
    assert again.exit_code == 0, again.output
    assert "does not fit the campaign's columns: column 'ctl_mode' is double" in again.output
    assert [p.name for p in CampaignStore(folder).quarantined_files()] == [f"{victim}.parquet"]
    assert _rows(folder)["ctl_mode"].tolist() == ["drift", "drift"]


def test_compaction_puts_fitting_rows_into_a_part_and_sets_the_misfit_aside(tmp_path, plugin,
                                                                            monkeypatch):
    plugin["summary"] = lambda n: {"mode": "drift"}
    result, folder = _launch(tmp_path, sets=3)
    assert result.exit_code == 0, result.output
    victim = _rows(folder).iloc[2]["run_id"]
    _write_conflicting_file(folder, victim)
    store = CampaignStore(folder)
    assert store.compact(min_files=1) == 2
    assert [p.name for p in store.quarantined_files()] == [f"{victim}.parquet"]
    assert store.read_rows().num_rows == 2 and not store.loose_files()


# -- fuzzing: random summaries never corrupt a harness column or wedge a folder ------------------

_KEYS = st.one_of(
    st.sampled_from(["run_id", "status", "departed", "v_ref_mps", "max_abs_lat_err_m", "arm",
                     "ctl_x", "CTL_X", "x", "X", "mode", "a b", "", "1", "patch0_mu",
                     "esc_intervention_time_s", "k" * 70]),
    st.text(min_size=0, max_size=12),
)
_VALUES = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True), st.integers(-10**30, 10**30),
    st.booleans(), st.text(max_size=8), st.none(), st.lists(st.integers(), max_size=2),
    st.dictionaries(st.text(max_size=2), st.integers(), max_size=1),
    st.sampled_from([np.float32(1.5), np.int64(3), np.bool_(True), np.array(2.0), 10**400]),
)
_SUMMARIES = st.lists(st.dictionaries(_KEYS, _VALUES, max_size=4), min_size=1, max_size=4)


class _Plugin:
    name = "fuzzed"


@settings(max_examples=60, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(summaries=_SUMMARIES)
def test_random_summaries_never_corrupt_harness_columns_nor_wedge_the_folder(
        template, tmp_path_factory, summaries):
    from drifteval.campaign.runner import RunResult
    from drifteval.campaign.query import run_query

    spec, runs, base = template
    folder = tmp_path_factory.mktemp("fuzz") / "c"
    store = CampaignStore(folder)
    harness = {k: v for k, v in base.row.items()}
    for run, summary in zip(runs, summaries):
        status, message, columns = outcome.controller_summary(_Plugin(), None, "ok", "",
                                                    summary_of=lambda _: summary)
        assert all(c.startswith("ctl_") for c in columns)
        row = {**harness, "run_id": run.run_id, "ice_set": run.ice_set, **columns,
               "status": status, "message": message}
        store.write_result(RunResult(run.run_id, row, None), run, spec_hash="h", provenance={})
    table = store.read_rows()
    assert table.num_rows == len(summaries)
    for name in ("v_ref_mps", "max_abs_lat_err_m", "departed", "arm", "campaign"):
        assert set(table[name].to_pylist()) == {harness[name]}, name
    assert sorted(table["run_id"].to_pylist()) == sorted(r.run_id for r in runs[:len(summaries)])
    assert store.scan(quarantine=True).damaged == [] and not store.quarantined_files()
    assert store.compact(min_files=1) == len(summaries)
    assert run_query(store, "SELECT count(*) AS n FROM runs")["n"][0] == len(summaries)


def _column(key: str) -> str:
    """The column of a plugin's summary key: its own name in the default namespace, else
    prefixed with it."""
    return key if key.startswith("ctl_") and len(key) > 4 else "ctl_" + key


# valid summaries: keys of letters, digits and _ naming distinct columns (whatever their case),
# values numbers (bools, numpy scalars and 0-d arrays among them) or strings
_GOOD_KEYS = st.from_regex(r"[A-Za-z0-9_]{1,20}", fullmatch=True)
_GOOD_VALUES = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True), st.integers(-10**30, 10**30),
    st.booleans(), st.text(max_size=8),
    st.sampled_from([np.float32(1.5), np.int64(3), np.bool_(True), np.array(2.0)]),
)
_GOOD_SUMMARIES = st.dictionaries(_GOOD_KEYS, _GOOD_VALUES, max_size=6).filter(
    lambda d: len({_column(k).lower() for k in d}) == len(d))
# one bad entry (key, value, the words of its refusal); a key "mode" comes first for the
# duplicate, whose column ctl_mode it names again
_BAD_ENTRIES = st.sampled_from([
    ("a b", 1.0, "is not a valid column name"), ("", 1.0, "is not a valid column name"),
    ("x-y", 1.0, "is not a valid column name"), (7, 1.0, "is not a valid column name"),
    ("k" * 70, 1.0, "makes the column ctl_kkkkkkkkkkkkkkkk... of 74 characters"),
    ("ctl_mode", 1.0, "names the column 'ctl_mode' as the key 'mode' does"),
    ("v", None, "has the value None of type NoneType"),
    ("v", [1], "has the value [1] of type list"), ("v", {"a": 1}, "of type dict"),
    ("v", 10**400, "of type int; summary values are numbers or strings"),
    ("v", "\ud800", "has a string that is not valid UTF-8"),
])


@settings(max_examples=300, deadline=None, derandomize=True)
@given(summary=_GOOD_SUMMARIES, bad=st.none() | _BAD_ENTRIES, at=st.integers(0, 6))
def test_a_summary_is_stored_in_the_namespace_or_refused_as_a_whole(summary, bad, at):
    """A valid summary is stored whole, each key in its column with its value as a float or
    the string; the same summary with one bad entry is refused, naming that entry's key."""
    if bad is None:
        columns = reports.summary_columns(_Plugin(), summary)
        assert list(columns) == [_column(k) for k in summary]
        assert all(len(c) <= 64 for c in columns)
        for key, value in summary.items():
            got = columns[_column(key)]
            if isinstance(value, str):
                assert got == value
            else:
                assert isinstance(got, float)
                assert got == float(value) or (math.isnan(got) and math.isnan(float(value)))
        assert not {c.lower() for c in columns} & {c.lower() for c in run_schema(2).names}
        return
    key, value, words = bad
    entries = [(k, v) for k, v in summary.items()
               if _column(k).lower() not in {"ctl_v", "ctl_mode"}]
    if key == "ctl_mode":
        entries = [*entries, ("mode", 1.0), (key, value)]
    else:
        entries.insert(min(at, len(entries)), (key, value))
    with pytest.raises(reports.ReportError) as err:
        reports.summary_columns(_Plugin(), dict(entries))
    shown = key if not isinstance(key, str) or len(key) <= 60 else key[:57] + "..."
    assert str(err.value).startswith(f"controller 'fuzzed': summary key {shown!r} "), err.value
    assert words in str(err.value), err.value


def test_the_schema_refuses_a_type_change_and_accepts_nulls():
    declared = CampaignSchema()
    declared.add(pa.schema([("ctl_x", pa.string())]), "run a")
    assert declared.misfit(pa.schema([("ctl_x", pa.null())])) is None
    assert declared.misfit(pa.schema([("ctl_x", pa.float64())]))[0] == "ctl_x"
    assert declared.misfit(pa.schema([("departed", pa.string())]))[1].endswith(
        "the campaign's is bool (fixed by the harness)")
    assert declared.misfit(pa.schema([("patch7_axle", pa.float64())])) is not None
