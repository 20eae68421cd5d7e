"""``drifteval analyze sides``: S3's escape sides from the command line, and their figure
(:func:`drifteval.plots.s3_sides.plot_costs`). The OCP solves take minutes, so the command's
tests stand a synthetic comparison in for :func:`drifteval.analysis.s3_sides.compare_sides`;
tests/test_sensitivity.py tests the cost terms and the sides themselves."""

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from drifteval.analysis import s3_sides
from drifteval.cli import app

runner = CliRunner()


def synthetic_result(label: str, t_decision_s: float = 4.2) -> s3_sides.SidesResult:
    """Two instants; the left plan cheaper at the first, the right at the second."""
    rows = []
    for t, (j_left, j_right) in zip((t_decision_s, t_decision_s + 0.2), ((10.0, 40.0),
                                                                        (30.0, 15.0))):
        for side, cost in (("left", j_left), ("right", j_right)):
            rows.append({"t_s": t, "s_m": 300.0, "e_m": -1.8, "side": side, "cost": cost,
                         **{term: cost / len(s3_sides.TERMS) for term in s3_sides.TERMS},
                         "mpc_side": "left", "mpc_plan_cost": 100.0})
    return s3_sides.SidesResult(table=pd.DataFrame.from_records(rows), t_decision_s=t_decision_s,
                                metrics={"collided": False}, vehicle_preset=label)


@pytest.fixture
def compared(monkeypatch):
    calls = []

    def fake(scenario, *, times_s=None, every_s=0.2, label="", iters=s3_sides.SQP_ITERS,
             **mpc_options):
        calls.append({"vehicle": scenario.vehicle, "times_s": times_s, "iters": iters,
                      "options": mpc_options, "label": label})
        return synthetic_result(label)

    monkeypatch.setattr(s3_sides, "compare_sides", fake)
    return calls


def test_sides_prints_both_costs_and_writes_the_figure(tmp_path, compared):
    png = tmp_path / "sides.png"
    result = runner.invoke(app, ["analyze", "sides", "--vehicle-preset", "lc500",
                                 "--vehicle-preset", "lc500-paper", "--times", "4.2,4.4",
                                 "--iters", "3", "--option", "sqp_iters=2", "--plot", str(png)])
    assert result.exit_code == 0, result.output
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert [c["label"] for c in compared] == ["lc500", "lc500-paper"]
    assert compared[0]["vehicle"] != compared[1]["vehicle"]
    assert compared[0]["times_s"] == (4.2, 4.4) and compared[0]["iters"] == 3
    assert compared[0]["options"] == {"sqp_iters": 2}
    assert "J_left" in result.output and "right_over_left" in result.output
    assert f"figure: {png}" in result.output


def test_sides_csv_has_the_ratio_and_the_cheaper_side(compared):
    result = runner.invoke(app, ["analyze", "sides", "--format", "csv"])
    assert result.exit_code == 0, result.output
    costs = result.output.split("\n\n")[0]
    assert costs.splitlines()[0].startswith("t_s,s_m,e_m,J_left,J_right,right_over_left,cheaper")
    assert [line.split(",")[6] for line in costs.splitlines()[1:]] == ["left", "right"]
    assert compared[0]["iters"] == s3_sides.SQP_ITERS


@pytest.mark.parametrize("args, message", [
    (["--vehicle-preset", "nope"], "--vehicle-preset must be one of lc500, lc500-paper"),
    (["--option", "nope=1"], "--option nope: unknown option of controller 'mpc'"),
    (["--plot", "x.pdf"], "--plot must end in .png or .svg"),
    (["--times", "4,x"], "--times must be comma-separated numbers in s"),
    (["--iters", "0"], "--iters"),
])
def test_sides_bad_input_is_one_line_before_any_solve(compared, args, message):
    result = runner.invoke(app, ["analyze", "sides", *args])
    assert result.exit_code == 2
    assert message in " ".join(result.output.split())
    assert compared == []


def test_sides_help_names_the_default_iterations():
    result = runner.invoke(app, ["analyze", "sides", "--help"], env={"COLUMNS": "200"})
    assert result.exit_code == 0
    assert f"default {s3_sides.SQP_ITERS} " in " ".join(result.output.split())


def test_cost_figure_has_a_panel_per_car_on_a_log_scale():
    from drifteval.plots.s3_sides import plot_costs

    fig = plot_costs({"a": synthetic_result("a"), "": synthetic_result("lc500-paper")})
    axes = fig.axes
    assert [ax.get_title() for ax in axes] == ["a", "lc500-paper"]
    assert all(ax.get_yscale() == "log" for ax in axes)
    left, right, mpc = axes[0].lines
    np.testing.assert_allclose(left.get_xdata(), [0.0, 0.2])
    np.testing.assert_allclose(right.get_ydata(), [40.0, 15.0])
    np.testing.assert_allclose(mpc.get_ydata(), [100.0, 100.0])
