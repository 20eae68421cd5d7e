"""``drifteval query`` writes every DuckDB value exactly, in the forms of
:mod:`drifteval.campaign.query`'s docstring (docs/interfaces.md, section 3): integers of any
width with every digit, a wide DECIMAL as its text, TIMETZ with its offset, INTERVAL with its
months, nested values recursively; CSV cells are those forms with NULL apart from NaN and
from the empty text; a refused query says what was refused, exit code 2, one line. The folder
is a campaign launched with ``--max-runs 0`` (no run: the queries read literals). At the end:
:func:`drifteval._io.json_exact` and ``json_safe`` on every Python value a query can give, and
``--format json`` on a campaign with a run, where inf and nan stay apart from NULL."""

import json
import math
import shutil
import uuid
from datetime import date, datetime, time, timedelta, timezone
from decimal import Decimal
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from drifteval._io import json_exact, json_safe
from tests.helpers import one_error_line, run_cli, write_spec


@pytest.fixture(scope="module")
def folder(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("formats")
    spec = write_spec(tmp / "c.toml", sets=1, speeds=(20,))
    result = run_cli("run", spec, "--results", tmp / "r", "--max-runs", 0)
    assert result.exit_code == 0, result.output
    return tmp / "r" / "c"


def query(folder: Path, sql: str, fmt: str) -> str:
    result = run_cli("query", folder, sql, "--format", fmt)
    assert result.exit_code == 0 and not result.stderr, result.output
    return result.stdout


UHUGEINT_MAX = 2**128 - 1
# (SQL of one value, its JSON form): every digit, every part of the value (a month, an offset),
# never a float that only rounds to it
JSON_FORMS = [
    ("170141183460469231731687303715884105727::HUGEINT", 2**127 - 1),
    ("(-170141183460469231731687303715884105727 - 1)::HUGEINT", -2**127),
    ("340282366920938463463374607431768211455::UHUGEINT", UHUGEINT_MAX),
    ("123456789012345678901234567.123456789::DECIMAL(38, 9)",
     "123456789012345678901234567.123456789"),
    ("'123456789012345678901234567890123456789012345'::BIGNUM",
     "123456789012345678901234567890123456789012345"),
    ("TIMETZ '12:34:56.5+05:30'", "12:34:56.5+05:30"),
    ("'12:34:56.123456789'::TIME_NS", "12:34:56.123456789"),
    ("TIMESTAMPTZ '2024-01-02 03:04:05.5+02'", "2024-01-02T01:04:05.5+00:00"),
    ("'infinity'::DATE", "infinity"),
    ("'-infinity'::TIMESTAMP", "-infinity"),
    ("DATE '20000-01-01'", "20000-01-01"),
    ("INTERVAL '1 month'", "P1M"),
    ("INTERVAL '1 year 2 months -3 days -90 minutes -0.5 seconds'", "P1Y2M-3DT-1H-30M-0.5S"),
    ("INTERVAL '100 hours 0.000001 seconds'", "PT100H0.000001S"),
    ("INTERVAL '0 seconds'", "PT0S"),
    ("[INTERVAL '1 month', NULL]", ["P1M", None]),
    ("[TIMETZ '01:02:03-07']::TIMETZ[1]", ["01:02:03-07"]),
    ("[1.5::DECIMAL(20, 2)]", ["1.50"]),
    ("{'a': 340282366920938463463374607431768211455::UHUGEINT, 'b': [INTERVAL '2 days']}",
     {"a": UHUGEINT_MAX, "b": ["P2D"]}),
    ("row(1, INTERVAL '2 days')", [1, "P2D"]),
    ("MAP {INTERVAL '1 day': INTERVAL '1 month'}", {"P1D": "P1M"}),
    ("MAP {[1, 2]: 'a'}", [{"key": [1, 2], "value": "a"}]),
    ("union_value(k := INTERVAL '1 month')", "P1M"),
]


@pytest.mark.parametrize("sql, form", JSON_FORMS, ids=[s for s, _ in JSON_FORMS])
def test_json_writes_each_type_exactly(folder, sql, form):
    out = query(folder, f"SELECT {sql} AS x", "json")
    assert json.loads(out) == [{"x": form}]
    if isinstance(form, int):  # the digits themselves, not a float that rounds to them
        assert f'"x": {form}' in out


def test_json_keeps_every_interval_in_order(folder):
    # the forms are made in SQL around the query's own result: its ORDER BY holds
    out = query(folder, "SELECT range AS k, to_months(range) + to_days(1) AS i FROM range(3000) "
                        "ORDER BY k DESC", "json")
    def form(k):
        years, months = divmod(k, 12)
        return f"P{f'{years}Y' if years else ''}{f'{months}M' if months else ''}1D"

    assert json.loads(out) == [{"k": k, "i": form(k)} for k in range(2999, -1, -1)]


def test_csv_has_one_convention_for_null_nan_empty_text_blobs_and_nesting(folder):
    sql = ("SELECT NULL::DOUBLE AS z, 'nan'::DOUBLE AS n, '-inf'::DOUBLE AS m, '' AS e, "
           "NULL::VARCHAR AS zs, '\\xAA\\x00'::BLOB AS b, [1.5, NULL, 'nan'::DOUBLE] AS l, "
           "{'a': 'x,y', 'b': [true]} AS s, MAP {1: 'one'} AS mp, true AS t, "
           "'say \"hi\"' AS q, 340282366920938463463374607431768211455::UHUGEINT AS h, "
           "INTERVAL '1 month' AS i, TIMETZ '12:34:56+05:30' AS tz, 0.1::FLOAT AS f")
    assert query(folder, sql, "csv").splitlines() == [
        "z,n,m,e,zs,b,l,s,mp,t,q,h,i,tz,f",
        ',nan,-inf,"",,qgA=,"[1.5,null,""nan""]","{""a"":""x,y"",""b"":[true]}",'
        '"{""1"":""one""}",true,"say ""hi""",340282366920938463463374607431768211455,P1M,'
        '12:34:56+05:30,0.10000000149011612']


def test_text_keeps_nan_apart_from_null_and_every_digit(folder):
    out = query(folder, "SELECT 'nan'::DOUBLE AS n, NULL::DOUBLE AS z, "
                        "340282366920938463463374607431768211455::UHUGEINT AS h, "
                        "INTERVAL '1 month' AS i", "text")
    assert out.splitlines()[2].split() == ["nan", "-", str(UHUGEINT_MAX), "P1M"]


MESSAGES = [
    ("INSTALL httpfs", "INSTALL is not allowed: a query is read-only, one SELECT statement "
                       "over the views runs and traces"),
    ("/* x */ FORCE INSTALL httpfs", "FORCE INSTALL is not allowed: a query is read-only, "
                                     "one SELECT statement over the views runs and traces"),
    ("PIVOT runs ON arm", "PIVOT is not allowed: a query is read-only, one SELECT statement "
                          "over the views runs and traces"),
    ("ATTACH 'x.db'; CREATE TABLE t AS SELECT 1", "ATTACH and CREATE are not allowed: a query "
                                                  "is read-only, one SELECT statement over the "
                                                  "views runs and traces"),
    ("SELECT 1; SELECT 2", "one SQL statement per query, got 2: run them one at a time, or "
                           "join them in one SELECT (UNION ALL, WITH)"),
    (";", "one SQL statement per query, got 0"),
]


@pytest.mark.parametrize("sql, message", MESSAGES, ids=[s for s, _ in MESSAGES])
def test_a_refused_query_says_what_was_refused(folder, sql, message):
    assert one_error_line(run_cli("query", folder, sql)) == f"Error: {message}"


def test_a_damaged_manifest_is_named_and_the_rows_still_read(folder, tmp_path):
    copy = tmp_path / "c"
    shutil.copytree(folder, copy)
    manifest = copy / "manifest.json"
    manifest.write_text('{"spec": {"campaign": ')  # cut short
    result = run_cli("query", copy, "SELECT count(*) AS n FROM runs", "--format", "csv")
    assert result.exit_code == 0 and result.stdout.split() == ["n", "0"], result.output
    assert result.stderr.splitlines() == [
        f"warning: {manifest} is damaged (Expecting value: line 1 column 23 (char 22)); "
        "nothing was changed: restore it, or move the folder away to start afresh; this query "
        "reads the run files without it"]


# -- the JSON of stored values and of a campaign with a run ------------------------------------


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


# types Python's json module has no form for: each needs json_exact's
TYPES_SQL = ("SELECT [1, NULL, 3] AS l, '\\xAA\\x00'::BLOB AS b, "
             "'12345678-1234-5678-1234-567812345678'::UUID AS u, "
             "INTERVAL '1 month 3 days 4 hours' AS i, TIME '12:34:56' AS t, "
             "TIMESTAMP '2024-01-02 03:04:05' AS ts, 1.25::DECIMAL(10, 2) AS d, "
             "{'a': 1, 'b': [1.5, 2.5]} AS s, MAP {'k': 1, 'j': NULL} AS m, "
             "[{'x': 1}] AS ls, [[1, 2], [3]] AS ll")


def test_query_json_gives_lists_blobs_uuids_intervals_and_times_a_json_form(one_run_folder):
    result = run_cli("query", one_run_folder, TYPES_SQL, "--format", "json")
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout) == [{
        "l": [1, None, 3], "b": "qgA=", "u": "12345678-1234-5678-1234-567812345678",
        "i": "P1M3DT4H",  # its month kept (JSON_FORMS above has every form)
        "t": "12:34:56", "ts": "2024-01-02T03:04:05", "d": 1.25,
        "s": {"a": 1, "b": [1.5, 2.5]}, "m": {"k": 1, "j": None}, "ls": [{"x": 1}],
        "ll": [[1, 2], [3]]}]
    for fmt in ("csv", "text"):  # and the other formats print them
        result = run_cli("query", one_run_folder, TYPES_SQL, "--format", fmt)
        assert result.exit_code == 0, result.output
        assert result.stdout.splitlines()[0].split(",")[0].split()[0] == "l"


def test_query_json_keeps_inf_and_nan_apart_from_null(one_run_folder):
    # needs the query's frame to keep NULL apart from NaN (campaign/query.py) and format_frame
    # to use json_exact for queries
    sql = ("SELECT k, x, 'inf'::DOUBLE AS p, '-inf'::FLOAT AS n, [1.5, 'nan'::DOUBLE, NULL] AS l, "
           "DATE '2024-01-02' AS dt FROM (VALUES (1, 'nan'::DOUBLE), (2, NULL)) t(k, x) ORDER BY k")
    result = run_cli("query", one_run_folder, sql, "--format", "json")
    assert result.exit_code == 0, result.output
    common = {"p": "inf", "n": "-inf", "l": [1.5, "nan", None], "dt": "2024-01-02"}
    assert json.loads(result.stdout) == [{"k": 1, "x": "nan", **common},
                                         {"k": 2, "x": None, **common}]
    # a run's metrics: a number, or null where the run has none
    got = json.loads(run_cli("query", one_run_folder, "SELECT max_abs_lat_err_m AS m, "
                             "NULL::DOUBLE AS z FROM runs", "--format", "json").stdout)
    assert isinstance(got[0]["m"], float) and got[0]["z"] is None
    # the summary table's missing medians stay null (a median over no runs is SQL NULL)
    table = json.loads(run_cli("table", one_run_folder, "--format", "json").stdout)
    assert all(isinstance(r["median_max_abs_lat_err_m"], float) for r in table)
