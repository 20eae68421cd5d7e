"""Honest intervals where a count is shown: every count of Table I and of the S3 table carries
its share of the counted runs (ok and ended) with the exact Clopper-Pearson interval, and the
paired comparison of two arms' events on the same units is McNemar's exact test on the
discordant pairs. Reference values come from scipy's binomtest; the rows are written by hand
into campaign folders (no simulation)."""

import math
import re

import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from scipy.stats import binomtest
from typer.testing import CliRunner

from drifteval.analysis import stats
from drifteval.campaign.aggregate import format_frame, summary_table, table_title
from drifteval.campaign.launch import load_folder_campaign
from drifteval.campaign.store import TIMEOUT, CampaignStore
from drifteval.cli import app
from drifteval.pages import report
from tests.helpers import blank_metrics, page_section, write_folder

runner = CliRunner()
SPEC = """
[campaign]
name = "exact"
seed = 7

[scenario]
kind = "s2"

[ice]
sets = 12

[grid]
controller = ["mpc", "esc"]
v_ref_mps = [20, 25]
"""
# At 25 m/s: mpc departs on sets 0-6, esc on 5-7 and 11; mpc's set 11 is lost (a timeout whose
# row still says departed: it must count nowhere), esc's set 10 ended (solver_failed) off the
# lane: counted. Every esc run at 25 m/s spins (|beta| > 10 deg: k = n). Nobody departs at 20.
MPC_DEPARTS, ESC_DEPARTS = set(range(7)), {5, 6, 7, 10, 11}
LOST_MPC, ENDED_ESC = 11, 10
S3_SPEC = """
[campaign]
name = "exact3"
seed = 8

[scenario]
kind = "s3"

[ice]
sets = 10

[grid]
controller = ["mpc", "esc"]
v_ref_mps = [25]
"""
MPC_COLLIDES, ESC_COLLIDES = {0}, {0, 1, 2, 3, 4, 5}


def s2_metrics(spec):
    i, arm, fast = spec.ice_set, spec.arm, spec.v_ref_mps == 25
    departs = fast and i in (MPC_DEPARTS if arm == "mpc" else ESC_DEPARTS)
    row = {**blank_metrics(), "mean_abs_lat_err_m": 0.1, "distance_m": 800.0,
           "max_abs_lat_err_m": 3.0 if departs else 0.5, "departed": departs,
           "max_abs_beta_deg": 30.0 if fast and arm == "esc" else 4.0}
    if fast and (arm, i) == ("mpc", LOST_MPC):
        row.update(status=TIMEOUT, message="run ended: timeout", error=TIMEOUT, departed=True,
                   mean_abs_lat_err_m=math.nan, max_abs_lat_err_m=math.nan)
    if fast and (arm, i) == ("esc", ENDED_ESC):
        row.update(status="solver_failed", message="controller step failed",
                   error="controller step failed")
    return row


def s3_metrics(spec):
    collides = spec.ice_set in (MPC_COLLIDES if spec.arm == "mpc" else ESC_COLLIDES)
    return {**blank_metrics(), "collided": collides,
            "min_clearance_m": 0.0 if collides else 1.0 + spec.ice_set, "max_off_road_m": 0.0,
            "max_abs_beta_deg": 3.0, "max_abs_lat_err_m": 0.5, "mean_abs_lat_err_m": 0.1}


def scipy_ci(k: int, n: int) -> tuple[float, float]:
    ci = binomtest(k, n).proportion_ci(confidence_level=0.95, method="exact")
    return ci.low, ci.high


def mcnemar_reference(b: int, c: int) -> float:
    return 1.0 if b + c == 0 else binomtest(b, b + c, 0.5).pvalue


@pytest.fixture(scope="module")
def s2(tmp_path_factory):
    folder, rows = write_folder(tmp_path_factory.mktemp("results") / "exact", SPEC, s2_metrics)
    campaign = load_folder_campaign(folder)
    table = stats.with_exact_intervals(summary_table(campaign, CampaignStore(folder)))
    return {"folder": folder, "campaign": campaign, "table": table,
            "runs": stats.load_runs(folder)}


@pytest.fixture(scope="module")
def page(s2, tmp_path_factory):
    out = tmp_path_factory.mktemp("report") / "exact.html"
    return report.build_report(s2["folder"], out, trace_figures=False).read_text("utf-8")


def cell(table: pd.DataFrame, v: float, arm: str) -> pd.Series:
    return table[(table.v_ref_mps == v) & (table.arm == arm)].iloc[0]


# -- Clopper-Pearson columns -----------------------------------------------------------------------


def test_every_count_has_scipys_exact_interval_over_the_counted_runs(s2):
    table = s2["table"]
    for r in table.itertuples():
        n = r.n_ok + r.n_ended  # the counted runs: the lost one is in neither k nor n
        for count in ("n_departed", "n_beta_over_10deg"):
            k = getattr(r, count)
            share, low, high = stats.proportion_columns(count)
            assert getattr(r, share) == pytest.approx(k / n, rel=1e-12)
            assert (getattr(r, low), getattr(r, high)) == pytest.approx(scipy_ci(k, n),
                                                                          rel=1e-12)
    mpc, esc = cell(table, 25.0, "mpc"), cell(table, 25.0, "esc")
    assert (mpc.n_departed, mpc.n_ok + mpc.n_ended) == (7, 11)  # the lost run counts nowhere
    assert (esc.n_departed, esc.n_ended) == (5, 1)  # the ended run is counted, off the lane
    # the closed ends: no departure at 20 m/s starts at 0, every esc spin at 25 ends at 1
    assert cell(table, 20.0, "esc").p_departed_ci_low == 0.0
    assert esc.n_beta_over_10deg == 12 and esc.p_beta_over_10deg_ci_high == 1.0
    assert table.attrs["interval"].startswith("p_* with exact (Clopper-Pearson) 95% intervals")


def test_the_stored_summary_tables_carry_the_same_intervals(s2):
    from drifteval.campaign.aggregate import write_summary

    store = CampaignStore(s2["folder"])
    write_summary(s2["campaign"], store)
    stored = pq.read_table(store.tables_dir / "summary.parquet").to_pandas()
    for r in stored.itertuples():
        low, high = scipy_ci(r.n_departed, r.n_ok + r.n_ended)
        assert (r.p_departed_ci_low, r.p_departed_ci_high) == pytest.approx((low, high),
                                                                            rel=1e-12)
    assert pq.read_schema(store.tables_dir / "summary.parquet").field(
        "p_departed_ci_high").type == pa.float64()
    csv = pd.read_csv(store.tables_dir / "summary.csv")
    assert list(csv.columns) == list(stored.columns)
    md = (store.tables_dir / "summary.md").read_text()
    assert "Clopper-Pearson" in md.splitlines()[0]


def test_the_s3_collision_count_has_scipys_exact_interval(tmp_path):
    folder, _ = write_folder(tmp_path / "exact3", S3_SPEC, s3_metrics)
    table = stats.with_exact_intervals(
        summary_table(load_folder_campaign(folder), CampaignStore(folder))).set_index("arm")
    for arm, collides in (("mpc", MPC_COLLIDES), ("esc", ESC_COLLIDES)):
        r = table.loc[arm]
        assert r.n_collided == len(collides) and r.p_collided == len(collides) / 10
        assert (r.p_collided_ci_low, r.p_collided_ci_high) == pytest.approx(
            scipy_ci(len(collides), 10), rel=1e-12)


def test_a_cell_without_counted_runs_has_no_share_and_a_count_above_n_is_refused():
    table = stats.with_exact_intervals(pd.DataFrame({"n_departed": [0], "n_ok": [0],
                                                     "n_ended": [0]}))
    assert table[list(stats.proportion_columns("n_departed"))].isna().all(axis=None)
    with pytest.raises(ValueError, match=r"count must be in \[0, n\]"):
        stats.proportion_ci(5, 4)


# -- McNemar's exact test --------------------------------------------------------------------------


def paired_rows(b: int, c: int, both: int, neither: int) -> pd.DataFrame:
    """Rows of mpc and esc on b + c + both + neither ice sets at one speed: mpc alone departs
    on b sets, esc alone on c, both on ``both``, neither on the rest."""
    pattern = [(True, False)] * b + [(False, True)] * c + [(True, True)] * both \
        + [(False, False)] * neither
    rows = []
    for i, flags in enumerate(pattern):
        for arm, departed in zip(("mpc", "esc"), flags):
            rows.append({"arm": arm, "controller": arm, "v_ref_mps": 25.0, "ice_set": i,
                         "status": "ok", "departed": departed, "max_abs_beta_deg": 4.0,
                         "max_abs_lat_err_m": 3.0 if departed else 0.5})
    return pd.DataFrame(rows)


@pytest.mark.parametrize("b, c, both, neither",
                         [(0, 0, 2, 4), (0, 0, 0, 6), (4, 0, 1, 5), (7, 2, 0, 3), (5, 5, 3, 0),
                          (12, 3, 2, 2), (1, 9, 0, 0)])
def test_mcnemar_is_scipys_binomial_test_of_the_discordant_pairs(b, c, both, neither):
    runs = paired_rows(b, c, both, neither)
    row = stats.paired_event_tests(runs, "esc", ("departed",), ["mpc", "esc"]).iloc[0]
    assert (row.b_arm_only, row.c_baseline_only) == (b, c)
    assert (row.n_pairs, row.n_arm_events, row.n_baseline_events) == (
        b + c + both + neither, b + both, c + both)
    assert row.p_value == pytest.approx(mcnemar_reference(b, c), rel=1e-12)
    # the test is symmetric: swapping the arms swaps b and c and keeps p
    swapped = runs.assign(arm=runs.arm.map({"mpc": "esc", "esc": "mpc"}))
    other = stats.paired_event_tests(swapped, "esc", ("departed",), ["mpc", "esc"]).iloc[0]
    assert (other.b_arm_only, other.c_baseline_only) == (c, b)
    assert other.p_value == pytest.approx(row.p_value, rel=1e-12)
    # fewer discordant pairs than can reach p 0.05 stay out of the Holm family
    assert math.isnan(row.p_holm) == (b + c < stats.MIN_PAIRS)


def test_mcnemar_on_a_folder_pairs_the_counted_runs_and_drops_a_lost_one(s2):
    pe = stats.paired_event_tests(s2["runs"], "esc", stats.KIND_EVENTS["s2"], ["mpc", "esc"])
    fast = pe[pe.v_ref_mps == 25.0].set_index("event").loc["departed"]
    paired_sets = set(range(12)) - {LOST_MPC}  # esc departed on set 11: that pair is gone
    b = len((MPC_DEPARTS - ESC_DEPARTS) & paired_sets)
    c = len((ESC_DEPARTS - MPC_DEPARTS) & paired_sets)
    assert (fast.b_arm_only, fast.c_baseline_only) == (b, c) == (5, 2)
    assert (fast.n_pairs, fast.n_lost_pairs, fast.n_baseline_ended) == (11, 1, 1)
    assert fast.p_value == pytest.approx(mcnemar_reference(b, c), rel=1e-12)
    still = pe[pe.v_ref_mps == 20.0].set_index("event").loc["departed"]
    assert (still.b_arm_only, still.c_baseline_only, still.p_value) == (0, 0, 1.0)


# -- what the user sees ----------------------------------------------------------------------------


def test_the_report_shows_each_share_with_its_interval_and_the_discordant_pairs(s2, page):
    table = page_section(page, "Table I")
    for r in s2["table"].itertuples():
        n = r.n_ok + r.n_ended
        for k in (r.n_departed, r.n_beta_over_10deg):
            share, low, high = (report._percent(x) for x in (k / n, *scipy_ci(k, n)))
            assert f'{k} <span class="ci">{share} [{low}, {high}]</span>' in table
    assert "Clopper–Pearson" in table
    paired = page_section(page, "Paired counts")
    assert "McNemar's exact test" in paired
    b, c = 5, 2  # mpc against esc, departures at 25 m/s (see the folder test)
    assert (f'<td class="num">{b}</td><td class="num">{c}</td> '
            f'<td class="num">{report._p(mcnemar_reference(b, c))}</td>') in paired
    assert paired.count("left out of the Holm family") == 2  # both rows at 20 m/s: b + c = 0


def test_the_md_table_shows_the_interval_to_three_significant_digits(s2):
    result = runner.invoke(app, ["table", str(s2["folder"]), "--format", "md"])
    assert result.exit_code == 0, result.output
    lines = [line for line in result.stdout.splitlines() if line.startswith("|")]
    header = [h.strip() for h in lines[0].strip("|").split("|")]
    rows = [dict(zip(header, (x.strip() for x in line.strip("|").split("|"))))
            for line in lines[2:]]
    assert "Clopper-Pearson" in result.stdout.splitlines()[0]
    for row, r in zip(rows, s2["table"].itertuples()):
        assert (row["arm"], row["n_departed"]) == (r.arm, str(r.n_departed))  # counts kept
        low, high = scipy_ci(r.n_departed, r.n_ok + r.n_ended)
        assert (row["p_departed_ci_low"], row["p_departed_ci_high"]) == (
            f"{low:.3g}", f"{high:.3g}")
    # a share's small bound is not rounded to 0 (fixed 3 decimals would write 0.000)
    one_in_100 = stats.with_exact_intervals(pd.DataFrame({"n_departed": [1], "n_ok": [100]}))
    text = format_frame(one_in_100, "md", significant=stats.interval_columns(one_in_100))
    low = re.escape(f"{scipy_ci(1, 100)[0]:.3g}")
    assert re.search(rf"\| +{low} \|", text) and "0.000 " not in text
    assert "Clopper-Pearson" in table_title(s2["campaign"], s2["table"])
