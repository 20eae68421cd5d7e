"""Campaign figures, the HTML report and the analysis commands, on a tiny synthetic results
folder (rows written directly, no simulation): the page is one file holding the Table I numbers
and its figures, the outliers link to trace figures next to it, bad paths are one line and
exit code 2."""

import base64
import json
import re

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from drifteval.analysis import stats
from drifteval.campaign.expand import expand
from drifteval.campaign.runner import config_columns
from drifteval.campaign.spec import parse_campaign
from drifteval.cli import app
from drifteval.pages import report
from drifteval.sim.closed_loop import write_trace

runner = CliRunner()
SPEC = """
[campaign]
name = "tiny"
seed = 11
description = "synthetic store for the report tests"

[scenario]
kind = "s2"

[ice]
sets = 7
mu = 0.1
patches = [
  { axle = "front", start_m = 147, length_m = { uniform = [5, 15] } },
  { axle = "rear",  start_m = 415, length_m = { uniform = [5, 15] } },
]

[grid]
controller = ["mpc", "esc"]
v_ref_mps = [15, 25]
"""


def synthetic_trace(scenario, n=200):
    s = np.linspace(0.0, 800.0, n)
    z = np.zeros(n)
    bump = np.exp(-(((s - 430.0) / 20.0) ** 2))
    return pd.DataFrame({
        "t_s": s / scenario.v_ref_mps, "s_m": s, "e_m": scenario.e_ref_m + 0.8 * bump,
        "beta_rad": -0.2 * bump, "V_mps": scenario.v_ref_mps - bump, "dphi_rad": z,
        "r_radps": 0.3 * bump, "dFz_x_N": z, "omega_fl_radps": z + 60, "omega_fr_radps": z + 60,
        "omega_rl_radps": z + 60, "omega_rr_radps": z + 60, "delta_rad": -0.05 * bump,
        "tau_eng_Nm": 300 + 1000 * bump, "tau_brake_fl_Nm": z, "tau_brake_fr_Nm": z,
        "tau_brake_rl_Nm": z, "tau_brake_rr_Nm": -500 * bump, "mu_fl": z + 0.4,
        "mu_fr": z + 0.4, "mu_rl": z + 0.4, "mu_rr": z + 0.4,
    })


def metrics_of(spec):
    """Known metrics: errors grow with speed and ice set, ESC's are twice MPC's (ESC's max
    error is 3x at 25 m/s), one MPC run at 25 m/s departs to 20 m."""
    k = (spec.ice_set + 1) * spec.v_ref_mps / 15.0
    factor = 1.0 if spec.controller == "mpc" else (2.0 if spec.v_ref_mps < 20 else 3.0)
    mean_err, max_err = 0.01 * k * factor, 0.1 * k * factor
    if spec.controller == "mpc" and spec.v_ref_mps == 25 and spec.ice_set == 6:
        max_err = 20.0
    return {"mean_abs_lat_err_m": mean_err, "max_abs_lat_err_m": max_err,
            "max_abs_beta_deg": (12.0 if spec.controller == "mpc" else 6.0) + spec.ice_set,
            "departed": max_err > 1.85, "aborted": max_err >= 20.0, "max_off_road_m": 0.0,
            "collided": False, "min_clearance_m": float("nan"),
            "min_speed_mps": spec.v_ref_mps - 1.0, "distance_m": 800.0,
            "sim_time_s": 800.0 / spec.v_ref_mps, "status": "ok",
            "message": "reached s = 800 m", "error": None, "host": "testhost",
            "git_commit": "abc123", "drifteval_version": "0.1.0", "spec_hash": "feedbeef",
            "wall_time_s": 1.5, "started_at": pd.Timestamp("2025-01-01T00:00:00Z")}


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    folder = tmp_path_factory.mktemp("results") / "tiny"
    campaign = parse_campaign(SPEC, source="tiny.toml")
    (folder / "runs").mkdir(parents=True)
    manifest = {"format": 1, "campaign": "tiny", "spec_source": "tiny.toml", "spec_text": SPEC,
                "spec": campaign.to_dict(), "spec_hash": campaign.spec_hash(),
                "n_runs": len(expand(campaign)), "drifteval_version": "0.1.0",
                "git_commit": "abc123", "created_at": "2025-01-01T00:00:00+00:00",
                "updated_at": "2025-01-01T01:00:00+00:00", "history": []}
    (folder / "manifest.json").write_text(json.dumps(manifest))
    specs = expand(campaign)
    skipped = specs[-1]  # one run not done yet: the campaign is partial
    rows = []
    for spec in specs[:-1]:
        row = {**config_columns(spec), **metrics_of(spec)}
        rows.append(row)
        pd.DataFrame([row]).to_parquet(folder / "runs" / f"{spec.run_id}.parquet", index=False)
    worst = max(specs[:-1], key=lambda r: metrics_of(r)["max_abs_lat_err_m"])
    write_trace(folder / "traces" / f"{worst.run_id}.parquet",
                synthetic_trace(worst.scenario), worst.scenario, controller=worst.controller,
                run_id=worst.run_id)
    return {"folder": folder, "rows": pd.DataFrame(rows), "worst": worst, "skipped": skipped}


def test_report_is_one_html_file_with_table_one_and_embedded_figures(store, tmp_path):
    out = report.build_report(store["folder"], tmp_path / "report.html", n_outliers=3)
    page = out.read_text(encoding="utf-8")
    rows = store["rows"]
    # Table I medians of the synthetic rows, as printed
    for _, g in rows.groupby(["v_ref_mps", "controller"]):
        assert f"{np.median(g.mean_abs_lat_err_m):.3f}" in page
        assert f"{np.median(g.max_abs_lat_err_m):.3f}" in page
    assert f"PARTIAL: {len(rows)} of {len(rows) + 1} runs" in page
    # self-contained: the figures are inline PNGs that decode, nothing is fetched
    images = re.findall(r'src="data:image/png;base64,([A-Za-z0-9+/=]+)"', page)
    assert len(images) >= 4
    assert all(base64.b64decode(img)[:8] == b"\x89PNG\r\n\x1a\n" for img in images)
    assert not re.search(r'(src|href)="(https?:)?//', page) and "<link" not in page
    # provenance and the spec
    for text in ("feedbeef", "abc123", "testhost", "2025-01-01T00:00:00+00:00",
                 "synthetic store for the report tests", "v_ref_mps = [15, 25]"):
        assert text in page
    # statistics: 7 pairs at 15 m/s, 6 at 25 m/s (one ESC run missing), all MPC lower
    assert "Wilcoxon" in page and "[95% CI]" in page
    assert "7 of 7" in page and "n too small" not in page
    # the worst run (the 20 m departure) links to its trace figure next to the page
    worst = store["worst"].run_id
    link = f"report_files/{worst}.png"
    assert f'href="{link}"' in page and (tmp_path / link).stat().st_size > 10_000
    assert page.count("no trace stored") == 2  # the other two outliers have no trace


def test_ci_and_paired_tables_match_the_rows(store):
    runs = stats.load_runs(store["folder"])
    ci = stats.median_ci_table(runs)
    sel = ci[(ci.v_ref_mps == 15.0) & (ci.arm == "esc") & (ci.metric == "max_abs_lat_err_m")]
    expected = np.median([0.2 * (i + 1) for i in range(7)])
    assert sel["median"].item() == pytest.approx(expected)
    assert sel["ci_low"].item() <= expected <= sel["ci_high"].item()
    paired = stats.paired_tests(runs).set_index(["v_ref_mps", "metric"])
    at15 = paired.loc[(15.0, "mean_abs_lat_err_m")]
    assert at15["n_pairs"] == 7 and at15["n_arm_lower"] == 7 and at15["p_value"] < 0.05
    assert paired.loc[(25.0, "max_abs_lat_err_m"), "n_pairs"] == 6


def test_plot_campaign_writes_every_figure(store, tmp_path):
    result = runner.invoke(app, ["plot", "campaign", str(store["folder"]), "-o", str(tmp_path)])
    assert result.exit_code == 0, result.output
    names = {p.name for p in tmp_path.iterdir()}
    for stem in ("boxes_15mps", "boxes_25mps", "boxes_by_speed", "paired_max_lat_err_mpc_vs_esc",
                 "max_lat_err_vs_front_patch", "max_lat_err_vs_rear_patch"):
        assert {f"{stem}.png", f"{stem}.svg"} <= names


def test_report_command(store, tmp_path):
    out = tmp_path / "r.html"
    result = runner.invoke(app, ["report", str(store["folder"]), "-o", str(out), "--outliers",
                                 "2", "--no-trace-figures"])
    assert result.exit_code == 0, result.output
    assert out.is_file() and not (tmp_path / "r_files").exists()


def test_analyze_stability_and_plot_compare_commands(store, tmp_path):
    trace = store["folder"] / "traces" / f"{store['worst'].run_id}.parquet"
    table, fig = tmp_path / "stab.parquet", tmp_path / "stab.svg"
    result = runner.invoke(app, ["analyze", "stability", str(trace), "-o", str(table),
                                 "--plot", str(fig), "--window", "400:480"])
    assert result.exit_code == 0, result.output
    assert "local stability in s = 400-480 m" in result.stdout
    frame = pd.read_parquet(table)
    assert {"label", "s_m", "max_real_eig_1ps", "drdot_ddelta_1ps2"} <= set(frame.columns)
    assert fig.read_text().lstrip().startswith("<?xml")
    js = runner.invoke(app, ["analyze", "stability", str(trace), "--json"])
    assert js.exit_code == 0 and "runs" in json.loads(js.stdout)
    png = tmp_path / "cmp.png"
    result = runner.invoke(app, ["plot", "compare", str(trace), str(trace), "--layout", "s1",
                                 "-o", str(png)])
    assert result.exit_code == 0, result.output
    assert png.stat().st_size > 10_000


@pytest.mark.parametrize(
    "args, start",
    [
        (["report", "nowhere"], "Error: FOLDER is not a directory (got 'nowhere')"),
        (["report", "{tmp}"], "Error: {tmp} is not a campaign folder"),
        (["report", "{store}", "-o", "r.pdf"], "Error: --output must end in .html"),
        (["report", "{store}", "--outliers", "-1"], "Error: --outliers must be >= 0"),
        (["plot", "campaign", "nowhere"], "Error: FOLDER is not a directory"),
        (["plot", "campaign", "{store}", "--format", "pdf"], "Error: --format must be png, svg"),
        (["analyze", "stability", "missing.parquet"], "Error: TRACE is not a .parquet file"),
        (["analyze", "stability", "{bogus}"], "Error: TRACE '"),
        (["analyze", "stability", "{bogus}", "-o", "x.csv"], "Error: --output must end in"),
        (["analyze", "stability", "{bogus}", "--plot", "x.pdf"], "Error: --plot must end in"),
        (["analyze", "stability", "{bogus}", "--window", "a:b"], "Error: --window must be"),
        (["plot", "compare", "{bogus}", "--layout", "s9"], "Error: --layout must be one of"),
        (["plot", "compare", "{bogus}", "--range", "500:400"], "Error: --range must have"),
    ],
)
def test_bad_input_is_one_line_exit_2(args, start, store, tmp_path):
    bogus = tmp_path / "bogus.parquet"
    bogus.write_text("not parquet")
    subs = {"{tmp}": str(tmp_path), "{store}": str(store["folder"]), "{bogus}": str(bogus)}
    args = [subs.get(a, a) for a in args]
    result = runner.invoke(app, args)
    assert result.exit_code == 2, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(subs.get(start, start).replace(
        "{tmp}", str(tmp_path))), result.stderr
    assert "Traceback" not in result.output and result.stdout == ""


def test_compare_figures_colour_an_arm_as_the_campaign_figures_do():
    from drifteval.plots.campaign import arm_colours
    from drifteval.plots.compare import label_colours

    arms = arm_colours(["mpc", "esc", "stanley"])
    labels = label_colours(["MPC", "ESC (run-a)", "ESC (run-b)", "STANLEY"])
    assert labels == {"MPC": arms["mpc"], "ESC (run-a)": arms["esc"],
                      "ESC (run-b)": arms["esc"], "STANLEY": arms["stanley"]}
    assert len(set(arms.values())) == 3
