"""The report and the figure of the campaigns whose sets are decided as they run: an
[estimate] campaign's report shows the numbers `drifteval estimate` gives, its warnings and its
stage-by-stage figure; a [search] campaign's report lists its worst sets in margin order with
the command that exports them; an ordinary campaign's report has neither section."""

from __future__ import annotations

import html
import json
import re
from pathlib import Path

import pytest

from drifteval.analysis import adaptive
from drifteval.campaign.launch import load_folder_campaign
from drifteval.campaign.store import CampaignStore
from drifteval.pages import report
from tests.helpers import ADAPTIVE_BASE, ADAPTIVE_STAGES, run_cli

PNG = b"\x89PNG\r\n\x1a\n"
# a sideslip limit of 2 deg: most runs 'fail', so the estimate reaches its estimation stages;
# a second arm, a softer lane keeper, runs the estimation draws too
ESTIMATE = ADAPTIVE_BASE.replace('["esc"]', '["esc", "esc-soft"]') + """
[arms.esc-soft]
controller = "esc"
options = {{ k_lk_radpm = 0.045 }}""" + ADAPTIVE_STAGES
ORDINARY = ADAPTIVE_BASE.replace("[ice]\n", "[ice]\nsets = 4\n")


def campaign_folder(tmp: Path, text: str, name: str) -> Path:
    path = tmp / f"{name}.toml"
    path.write_text(text.format(name=name))
    result = run_cli("run", path, "--results", tmp / "r", "--jobs", 1)
    assert result.exit_code == 0, result.output
    return tmp / "r" / name


@pytest.fixture(scope="module")
def estimated(tmp_path_factory):
    return campaign_folder(tmp_path_factory.mktemp("estimate"), ESTIMATE, "est")


@pytest.fixture
def searched(adaptive_search_folder):
    """The TPE search ``srch`` (:data:`tests.helpers.ADAPTIVE_SEARCH`), finished."""
    return adaptive_search_folder


def section(page: str, anchor: str) -> str:
    """The page from ``anchor`` to the next heading."""
    start = page.index(anchor)
    end = page.find("<h2", start + 1)
    return page[start:end if end > 0 else None]


def table_rows(page: str, table_id: str) -> list[str]:
    table = page[page.index(f'id="{table_id}"'):]
    table = table[: table.index("</table>")]
    return table.split("<tr")[2:]  # after the header's


def sig(x) -> str:
    return f"{x:.3g}"


def test_the_estimate_report_shows_the_estimate_its_warnings_and_its_figure(estimated, tmp_path):
    listed = run_cli("estimate", estimated, "--json")
    assert listed.exit_code == 0, listed.output
    records = json.loads(listed.stdout)
    assert [r["arm"] for r in records] == ["esc", "esc-soft"]
    out = report.build_report(estimated, tmp_path / "report.html", trace_figures=False)
    page = out.read_text(encoding="utf-8")
    rows = table_rows(page, "estimate-table")
    assert len(rows) == len(records)
    for row, rec in zip(rows, records):
        assert f">{rec['arm']}</span>" in row and f"<code>{rec['status']}</code>" in row
        shown = [sig(rec["p"]), f"[{sig(rec['ci_low'])}, {sig(rec['ci_high'])}]",
                 f">{rec['runs']}<", f">{rec['failures']}<", f"{rec['ess']:.1f}",
                 f"{rec['plain_mc_runs']:,.0f}"]
        if rec["arm"] != "esc":  # against the driving arm, on the same draws
            shown += [sig(rec["diff"]), f"[{sig(rec['diff_ci_low'])}, "
                      f"{sig(rec['diff_ci_high'])}]", sig(rec["ratio"])]
        for text in shown:
            assert text in row, (text, row)
    warnings = section(page, 'id="estimate"').split('class="warn"')[1].split("</div>")[0]
    for rec in records:
        for text in rec["warnings"]:
            assert html.escape(text, quote=False) in warnings
    # the figure: embedded, and linked as a file next to the page
    (link,) = re.findall(r'href="(report_files/[^"]+)"', section(page, 'id="estimate"'))
    assert (tmp_path / link).read_bytes()[:8] == PNG
    assert "Not a sample" in page


def test_a_partial_estimate_reports_the_stages_it_has(tmp_path):
    path = tmp_path / "est.toml"
    path.write_text(ESTIMATE.format(name="est"))
    stopped = run_cli("run", path, "--results", tmp_path / "r", "--jobs", 1, "--max-runs", 10)
    assert stopped.exit_code == 0, stopped.output
    page = report.build_report(tmp_path / "r" / "est", tmp_path / "report.html",
                               trace_figures=False).read_text(encoding="utf-8")
    rows = table_rows(page, "estimate-table")
    assert len(rows) == 2 and all("<code>not started</code>" in row for row in rows)
    assert (tmp_path / "report_files" / "estimate.png").read_bytes()[:8] == PNG


def test_the_figure_ends_at_the_estimate_of_the_table(estimated, tmp_path):
    campaign = load_folder_campaign(estimated, check_controllers=False)
    store = CampaignStore(estimated)
    record = adaptive.estimate_rows(campaign, adaptive.advance(campaign, store))[0]  # esc's
    (chain,) = adaptive.chain_stages(campaign, store)
    kinds = [s.record.kind for s in chain.stages]
    n = campaign.estimate.runs_per_stage
    assert kinds.count("explore") * n == record["exploration_runs"]
    assert kinds.count("estimate") * n == record["estimation_runs"]
    assert [s.runs for s in chain.stages] == [n * (k + 1) for k in range(len(kinds))]
    final = chain.stages[-1].result.arms["esc"]
    assert (final.p, final.ci_low, final.ci_high) == (record["p"], record["ci_low"],
                                                      record["ci_high"])
    png = tmp_path / "estimate.png"
    result = run_cli("plot", "estimate", estimated, "-o", png)
    assert result.exit_code == 0, result.output
    assert png.read_bytes()[:8] == PNG and png.stat().st_size > 20_000


def test_plot_estimate_refuses_a_folder_that_is_no_estimate(searched, tmp_path):
    result = run_cli("plot", "estimate", searched, "-o", tmp_path / "x.png")
    assert result.exit_code == 2
    assert result.stderr.strip().splitlines() == [
        f"Error: FOLDER {searched} is not an [estimate] campaign (its spec has no [estimate])"]
    assert not (tmp_path / "x.png").exists()


def test_the_search_report_lists_the_worst_sets_in_margin_order(searched, tmp_path):
    listed = run_cli("failures", searched, "--json")
    assert listed.exit_code == 0, listed.output
    worst = json.loads(listed.stdout)
    page = report.build_report(searched, tmp_path / "report.html",
                               trace_figures=False).read_text(encoding="utf-8")
    rows = table_rows(page, "worst-sets-table")
    ids = [re.search(r"<code>([0-9a-f]{16})</code>", row)[1] for row in rows]
    assert ids == [r["run_id"] for r in worst] and len(ids) == 8
    margins = [float(re.findall(r'class="num">([+-][0-9.]+)</td>', row)[0]) for row in rows]
    assert margins == sorted(margins)
    for r, row in zip(worst, rows):  # each set with the value it ran with
        assert f"{r['parameters']['ice.patches[0].length_m']:.6g}" in row
    assert f"drifteval failures {searched} --export worst.toml" in section(page,
                                                                           'id="worst-sets"')
    assert 'id="estimate"' not in page


def test_an_ordinary_report_has_neither_section(tmp_path):
    folder = campaign_folder(tmp_path, ORDINARY, "plain")
    page = report.build_report(folder, tmp_path / "report.html",
                               trace_figures=False).read_text(encoding="utf-8")
    assert "<h2>Table I</h2>" in page
    for text in ('id="estimate"', 'id="worst-sets"', "Not a sample", "estimate.png"):
        assert text not in page
    assert not (tmp_path / "report_files").exists()
