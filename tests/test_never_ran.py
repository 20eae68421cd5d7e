"""A run that never ran is never ``ok``: a scenario whose start is already its end is refused
where the data says so (the spec check, ``simulate``), and any other run the plant ends before
its first control period is ``void``, which every table counts with the lost runs."""

from __future__ import annotations

import dataclasses

import pandas as pd
import pytest
from typer.testing import CliRunner

from drifteval.analysis import stats
from drifteval.cli import app
from drifteval.scenario.scenarios import OtherVehicle, ScenarioError, make_scenario
from drifteval.sim import closed_loop
from drifteval.sim.status import RunStatus

runner = CliRunner()
ICE = {"ice_s_m": 150.0, "ice_length_m": 10.0}  # behind an other car that starts near the ego
WIDE_ROAD = "[road]\nknots = [[0,0],[900,0]]\nn_lanes_each_way = 6\n"


def test_a_lane_beyond_the_abort_distance_is_refused_by_simulate(tmp_path):
    road = tmp_path / "r.toml"
    road.write_text(WIDE_ROAD)
    out = runner.invoke(app, ["simulate", "--scenario", "s2", "--controller", "mpc",
                              "--road", str(road), "--json"])
    assert out.exit_code == 2
    lines = out.output.strip().splitlines()
    assert len(lines) == 1 and "abort_lat_err_m 20 m must exceed" in lines[0]
    assert "|e_ref_m| = 20.35 m" in lines[0]


def test_a_lane_beyond_the_abort_distance_is_refused_by_the_spec_check(tmp_path):
    spec = tmp_path / "wide.toml"
    spec.write_text('campaign = { name = "wide", seed = 1 }\nscenario = { kind = "s2" }\n'
                    'ice = { sets = 2 }\ngrid = { controller = ["esc"], v_ref_mps = [20] }\n'
                    + WIDE_ROAD)
    out = runner.invoke(app, ["run", str(spec), "--results", str(tmp_path / "results")])
    assert out.exit_code == 2, out.output
    assert "abort_lat_err_m" in out.output and len(out.output.strip().splitlines()) == 1
    assert not (tmp_path / "results").exists()


@pytest.mark.parametrize("changes, field", [
    ({"distance_m": 0.2}, "distance_m"),  # less than one period at 25 m/s (0.5 m)
    ({"max_time_s": 0.01}, "max_time_s"),
    ({"abort_lat_err_m": 1.5}, "abort_lat_err_m"),  # the ego lane's centre is at -1.85 m
])
def test_a_run_that_would_end_at_its_start_is_refused(changes, field):
    with pytest.raises(ScenarioError) as err:
        make_scenario("s2", 25.0, **changes)
    assert err.value.field == field


def test_an_other_car_starting_inside_the_ego_car_is_refused():
    # at 25 m/s both, from s0 = 200 m, the other car starts at 2 * encounter - 200
    with pytest.raises(ScenarioError, match="start inside the ego car") as err:
        make_scenario("s3", other=OtherVehicle(encounter_s_m=201.0, lane_e_m=-1.85, **ICE))
    assert err.value.field == "other.encounter_s_m"
    make_scenario("s3", other=OtherVehicle(encounter_s_m=201.0, **ICE))  # its own lane: passes


def _unchecked(scenario, **changes):
    """``scenario`` with ``changes`` made past its validation: data the checks cannot see."""
    for name, value in changes.items():
        object.__setattr__(scenario, name, value)
    return scenario


@pytest.mark.parametrize("controller", ["esc", "mpc"])  # the device loop and the host loop
def test_a_run_aborted_at_its_start_is_void(controller):
    sc = _unchecked(make_scenario("s2", 25.0, distance_m=100.0), abort_lat_err_m=1.0)
    out = closed_loop.run(sc, controller)
    assert out.status is RunStatus.VOID and out.metrics["status"] == "void"
    assert out.message.startswith("the run never ran: it ended at t = 0.00")
    assert "aborted" in out.message


def test_a_collision_in_the_first_period_is_void():
    # the other car starts 1 m ahead of the ego's nose in its lane: they meet within 20 ms
    car = make_scenario("s3").vehicle
    enc = 200.0 + (car.body_length_m + 0.5) / 2.0
    sc = make_scenario("s3", other=OtherVehicle(encounter_s_m=enc, lane_e_m=-1.85 + 2.0, **ICE))
    sc = _unchecked(sc, other=dataclasses.replace(sc.other, lane_e_m=sc.e_ref_m))
    out = closed_loop.run(sc, "esc")
    assert out.status is RunStatus.VOID and "collision" in out.message


def test_a_void_run_counts_with_the_lost_runs_never_as_ok():
    rows = pd.DataFrame({"status": ["ok", "void", "solver_failed"],
                         "max_abs_lat_err_m": [0.5, 0.0, 3.0]})
    assert stats.outcome(rows).tolist() == ["ok", "lost", "ended"]
