"""``drifteval query`` writes every DuckDB value exactly, in the forms of
:mod:`drifteval.campaign.query`'s docstring (docs/interfaces.md, section 3): integers of any
width with every digit, a wide DECIMAL as its text, TIMETZ with its offset, INTERVAL with its
months, nested values recursively; CSV cells are those forms with NULL apart from NaN and
from the empty text; a refused query says what was refused, exit code 2, one line. The folder
is a campaign launched with ``--max-runs 0`` (no run: the queries read literals)."""

import json
import shutil
from pathlib import Path

import pytest

from tests.test_campaign_runs import run_cli, write_spec
from tests.test_small_fixes import one_error_line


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
# (SQL of one value, its JSON form); each was a float, a number DuckDB wrapped around, a value
# with a part dropped, or a traceback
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
