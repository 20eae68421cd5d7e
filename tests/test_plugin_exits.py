"""A controller plugin that calls sys.exit is a failed run, never the end of the campaign: in a
step or in its factory during an in-process (--jobs 1) campaign, an ``error`` row and the
campaign goes on; in the factory the spec's check calls, or in ``simulate``, one bounded line
that shows the scenario as ``<Scenario object>``. Runs are ESC on 150 m."""

import sys
from pathlib import Path

from tests.helpers import one_error_line, rows, run_cli, write_spec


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
                                                                              register_controller):
    # the step's SystemExit: needs run_task to catch it (campaign/runner.py)
    register_controller("exit_in_step", f"{__name__}:make_exit_in_step")
    register_controller("exit_at_25", f"{__name__}:make_exit_at_25")
    spec = write_spec(tmp_path / "c.toml", sets=1, speeds=(20, 25),
                      controllers=("exit_in_step", "exit_at_25", "esc"))
    result = run_cli("run", spec, "--results", tmp_path / "r", "--jobs", 1)
    assert result.exit_code == 0, result.output  # the campaign went on
    frame = rows(tmp_path / "r" / "c").set_index(["controller", "v_ref_mps"])
    assert len(frame) == 6
    for speed in (20.0, 25.0):
        row = frame.loc[("exit_in_step", speed)]
        assert row.status == "error"
        assert row.message.startswith(f"SystemExit: 9 (at {Path(__file__).name}:")
        assert row.message.endswith("in step)")
        assert frame.loc[("esc", speed), "status"] == "ok"
    assert frame.loc[("exit_at_25", 20.0), "status"] == "ok"
    row = frame.loc[("exit_at_25", 25.0)]
    assert row.status == "error" and "raised SystemExit: <Scenario object>" in row.message
    assert len(row.message) < 400
    assert "3 lost runs left out (error without metrics 3)" in result.stdout


def test_a_factory_that_exits_with_the_scenario_is_one_bounded_line(tmp_path):
    spec = write_spec(tmp_path / "c.toml", controllers=("sys:exit",))
    line = one_error_line(run_cli("run", spec, "--results", tmp_path / "r"), after_log=True)
    assert line.endswith("controller 'sys:exit': factory sys:exit raised SystemExit: "
                         "<Scenario object>")
    assert len(line) < 300 and not (tmp_path / "r").exists()
    line = one_error_line(run_cli("simulate", "--controller", "sys:exit"))
    assert line == ("Error: --controller controller 'sys:exit': factory sys:exit raised "
                    "SystemExit: <Scenario object>")
