"""The real loop: latency, jitter, sensor noise and actuator dynamics (drifteval.scenario.loop,
drifteval.scenario.loop_jax, drifteval.vehicle.actuators), and the MPC's latency compensation."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from drifteval.campaign.expand import expand, loop_seed
from drifteval.campaign.spec import SpecError, parse_campaign
from drifteval.control.base import Command
from drifteval.scenario.loop import Jitter, LoopConfig
from drifteval.scenario.scenarios import make_scenario
from drifteval.sim.closed_loop import run
from drifteval.sim.metrics import METRIC_COLUMNS

SPEC = """
[campaign]
name = "loop"
seed = 2025
[scenario]
kind = "s2"
distance_m = 200
[ice]
sets = 3
patches = [ { axle = "rear", start_m = 100, length_m = { uniform = [5, 15] } } ]
[grid]
controller = ["esc", "mpc"]
v_ref_mps = [20, 25]
"""


class StepSteer:
    """A host controller holding the cruise torque and stepping the steering at ``t_step``
    (a zero-order hold: ``u_start = u_end``), so the plant input shows when a command acts."""

    name = "step"

    def __init__(self, t_step: float = 0.5, delta: float = 0.02) -> None:
        self.t_step, self.delta = t_step, delta

    def init(self, scenario):
        return None

    def step(self, state, meas):
        u = np.array(meas.u_applied, dtype=float)
        u[0] = self.delta if meas.t >= self.t_step - 1e-9 else 0.0
        return Command(u_start=u.copy(), u_end=u), state, {}

    def summary(self, state):
        return {}


def _straight(v: float = 20.0, **changes):
    return make_scenario("s2", v, patches=(), distance_m=60.0, **changes)


# -- latency -------------------------------------------------------------------------------------


@pytest.mark.parametrize("period, latency", [(0.02, 0.02), (0.02, 0.04), (0.001, 0.007)])
def test_a_command_step_acts_exactly_latency_later(period, latency):
    sc = _straight(control_period_s=period, loop=LoopConfig(latency_s=latency))
    trace = run(sc, StepSteer(t_step=0.5), trace_every=1).trace
    t, delta, cmd = trace["t_s"].to_numpy(), trace["delta_rad"].to_numpy(), trace["cmd_delta_rad"]
    first_cmd = t[np.argmax(cmd.to_numpy() > 0)]
    first_act = t[np.argmax(delta > 0)]
    assert first_cmd == pytest.approx(0.5)
    assert first_act - first_cmd == pytest.approx(latency, abs=1e-9)
    assert np.all(delta[t < first_act - 1e-9] == 0.0) and np.all(delta[t >= first_act] == 0.02)


def test_jitter_delays_each_command_by_its_own_seeded_draw():
    jit = Jitter("uniform", 0.0, 0.005)
    sc = _straight(control_period_s=0.001, loop=LoopConfig(latency_s=0.01, jitter=jit, seed=3))
    delays = []
    for t_step in (0.3, 0.4, 0.5, 0.6):
        trace = run(sc, StepSteer(t_step=t_step), trace_every=1).trace
        t, delta = trace["t_s"].to_numpy(), trace["delta_rad"].to_numpy()
        delays.append(t[np.argmax(delta > 0)] - t_step)
    assert all(0.01 - 1e-9 <= d <= 0.015 + 1e-9 for d in delays)
    assert len({round(d, 6) for d in delays}) > 1  # a jitter, not a constant
    again = run(sc, StepSteer(t_step=0.5), trace_every=1).trace
    assert again["delta_rad"].to_numpy().tolist() == run(sc, StepSteer(t_step=0.5),
                                                         trace_every=1).trace["delta_rad"].tolist()


# -- the ideal loop is today's loop ---------------------------------------------------------------


def test_an_ideal_loop_gives_the_same_bits_as_no_loop_for_host_and_device_runs():
    base = make_scenario("s2", 25.0, distance_m=250.0)
    ideal = base.replace(loop=LoopConfig(latency_s=0.0, noise={"beta_deg": 0.0}, seed=9))
    for controller in ("esc", "mpc"):
        a, b = run(base, controller), run(ideal, controller)
        simulated = [m for m in METRIC_COLUMNS if m not in ("wall_time_s", "status")]
        assert np.array_equal(np.array([a.metrics[m] for m in simulated], dtype=float),
                              np.array([b.metrics[m] for m in simulated], dtype=float),
                              equal_nan=True)
        same = [c for c in a.trace if not c.startswith("mpc_solve_ms")]  # timings differ
        assert a.trace[same].equals(b.trace[same])


def test_a_spec_without_loop_keeps_its_scenario_json_and_the_loop_goes_into_ids_and_rows():
    plain = expand(parse_campaign(SPEC))
    assert all("loop" not in json.loads(r.scenario_json) for r in plain)
    looped = expand(parse_campaign(SPEC + "[loop]\nlatency_s = [0, 0.02]\n[loop.noise]\ne_m = 0.03\n"))
    assert len(looped) == 2 * len(plain)
    assert not {r.run_id for r in plain} & {r.run_id for r in looped}
    from drifteval.campaign.runner import config_columns

    row = config_columns(looped[1])
    assert row["loop_latency_s"] in (0.0, 0.02) and row["loop_noise_e_m"] == 0.03
    assert row["loop_seed"] == loop_seed(2025, looped[1].ice_set)


# -- sensing -------------------------------------------------------------------------------------


def test_every_arm_and_speed_meets_the_same_noise_in_set_i_and_another_set_other_noise():
    spec = SPEC + "[loop.noise]\ne_m = 0.03\nbeta_deg = 0.3\n"
    runs = expand(parse_campaign(spec))
    seeds = {}
    for r in runs:
        seeds.setdefault(r.ice_set, set()).add(json.loads(r.scenario_json)["loop"]["seed"])
    assert all(len(s) == 1 for s in seeds.values())
    assert len({next(iter(s)) for s in seeds.values()}) == 3
    more = expand(parse_campaign(spec.replace("sets = 3", "sets = 5")))  # more sets, same draws
    assert {r.run_id for r in runs} <= {r.run_id for r in more}
    # the noise sequence itself: the same per control step at both speeds and for both arms
    errors = []
    for r in [r for r in runs if r.ice_set == 0]:
        sc = r.scenario.replace(distance_m=30.0)
        trace = run(sc, r.controller, trace_every=1).trace
        errors.append((trace["meas_e_m"] - trace["e_m"]).to_numpy()[:40])
    assert all(np.array_equal(errors[0], e) for e in errors[1:])
    assert np.std(errors[0]) == pytest.approx(0.03, rel=0.35)
    other_set = next(r for r in runs if r.ice_set == 1 and r.controller == "esc")
    trace = run(other_set.scenario.replace(distance_m=30.0), "esc", trace_every=1).trace
    assert not np.array_equal((trace["meas_e_m"] - trace["e_m"]).to_numpy()[:40], errors[0])


def test_the_device_esc_and_the_host_esc_see_the_same_noisy_loop():
    from tests.fault_plugins import make_host_esc

    sc = make_scenario("s2", 25.0, distance_m=250.0, loop=LoopConfig(
        latency_s=0.02, jitter=Jitter("uniform", 0.0, 0.004), noise={"beta_deg": 0.3, "e_m": 0.03,
        "r_radps": 0.005, "omega_radps": 0.5}, bias={"delta_deg": 0.1}, seed=11))
    device = run(sc, "esc")
    host = run(sc, make_host_esc(sc))
    for key in ("max_abs_lat_err_m", "mean_abs_lat_err_m", "max_abs_beta_deg"):
        assert host.metrics[key] == pytest.approx(device.metrics[key], rel=1e-9), key
    ideal = run(sc.replace(loop=None), "esc")
    assert device.metrics["mean_abs_lat_err_m"] != ideal.metrics["mean_abs_lat_err_m"]


def test_a_bias_reaches_the_controller_but_not_the_metrics():
    seen = []

    class Recorder(StepSteer):
        def step(self, state, meas):
            seen.append((meas.x_st[8], meas.x_plant[13], meas.x_plant[14] + math.atan2(
                meas.x_plant[4], meas.x_plant[3]), meas.x_st[7]))
            return super().step(state, meas)

    sc = _straight(loop=LoopConfig(bias={"e_m": 0.5, "dphi_deg": 1.0}))
    out = run(sc, Recorder(t_step=99.0), trace_every=1)
    e_st, e_plant, dphi_plant, dphi_st = np.array(seen).T
    assert np.allclose(e_st, e_plant) and np.allclose(dphi_st, dphi_plant)  # consistent
    assert np.allclose(e_st - out.trace["e_m"].to_numpy()[: len(e_st)], 0.5)
    assert out.metrics["max_abs_lat_err_m"] < 0.05  # the car itself stays in its lane


# -- actuators -----------------------------------------------------------------------------------


def test_the_steering_rate_limit_and_lag_bound_the_applied_steering():
    car = make_scenario("s2").vehicle
    limited = _straight(control_period_s=0.001,
                        vehicle=car.replace(steer_rate_limit_radps=0.5))
    trace = run(limited, StepSteer(t_step=0.2, delta=0.1), trace_every=1).trace
    t, delta = trace["t_s"].to_numpy(), trace["delta_rad"].to_numpy()
    assert np.all(np.abs(np.diff(delta)) <= 0.5 * 0.001 + 1e-12)
    assert delta[np.searchsorted(t, 0.3)] == pytest.approx(0.05, abs=1e-9)
    assert delta[np.searchsorted(t, 0.45)] == pytest.approx(0.1, abs=1e-12)

    lagged = _straight(control_period_s=0.001, vehicle=car.replace(steer_tau_s=0.1))
    trace = run(lagged, StepSteer(t_step=0.2, delta=0.1), trace_every=1).trace
    t, delta = trace["t_s"].to_numpy(), trace["delta_rad"].to_numpy()
    after = t >= 0.2 - 1e-9
    expected = 0.1 * (1.0 - np.exp(-(t[after] - 0.2) / 0.1))
    assert np.allclose(delta[after], expected, atol=1e-9)  # exact for a held command


# -- the MPC's latency compensation --------------------------------------------------------------


@pytest.mark.parametrize("latency", [0.02, 0.04])
def test_the_compensating_mpc_predicts_the_state_where_its_command_acts(latency):
    """Without ice the model is right but for the single-track simplification: the prediction
    at t + latency meets the plant there within 0.1 mm, 1 mm/s and 0.01 deg."""
    sc = make_scenario("s2", 25.0, patches=(), distance_m=150.0, loop=LoopConfig(latency_s=latency))
    trace = run(sc, "mpc", trace_every=1).trace
    n = int(round(latency / sc.control_period_s))  # row k planned from the state at row k + n
    pred, true = trace.iloc[: -1 - n], trace.iloc[n:-1]
    for planned, actual, tol in (("e_m", "e_m", 1e-4), ("V_mps", "V_mps", 1e-3),
                                 ("beta_rad", "beta_rad", np.radians(0.01)),
                                 ("r_radps", "r_radps", 1e-3)):
        err = np.abs(pred[f"mpc_plan_{planned}"].to_numpy() - true[actual].to_numpy())
        assert err.max() < tol, planned
    # a prediction, not the measurement: the car moved 0.5 m per 20 ms along s
    assert np.abs(pred["mpc_plan_s_m"].to_numpy() - true["s_m"].to_numpy()).max() < 1e-3
    assert np.abs(pred["s_m"].to_numpy() - true["s_m"].to_numpy()).min() > 0.4 * n


def test_compensation_keeps_the_mpc_on_the_road_where_the_plain_mpc_spins():
    sc = make_scenario("s2", 25.0, distance_m=520.0, loop=LoopConfig(latency_s=0.02))
    comp = run(sc, "mpc")
    assert comp.status == "ok" and comp.metrics["max_abs_lat_err_m"] < 1.0
    plain = run(sc, "mpc", compensate_latency=False)
    assert plain.metrics["max_abs_beta_deg"] > 90.0 or plain.metrics["max_abs_lat_err_m"] > 1.85


# -- bad input -----------------------------------------------------------------------------------


@pytest.mark.parametrize("section, key, fragment", [
    ("[loop]\nlatency_s = -0.01", "[loop].latency_s", "in [0, 1)"),
    ("[loop]\nlatency_s = 1.5", "[loop].latency_s", "in [0, 1)"),
    ("[loop]\nlatency_s = 0.0105", "[loop].latency_s", "whole number of 1 ms"),
    ("[loop]\nlatency_s = nan", "[loop].latency_s", "finite"),
    ("[loop]\njitter_s = { uniform = [-0.001, 0.004] }", "[loop].jitter_s", "below 0 s"),
    ("[loop]\njitter_s = { normal = [0.002, 0.001] }", "[loop].jitter_s", "below 0 s"),
    ("[loop]\nlatency_s = 0.9\njitter_s = { uniform = [0, 0.2] }", "[loop].jitter_s", "below 1 s"),
    ("[loop.noise]\nbeta_deg = -0.3", "[loop.noise].beta_deg", ">= 0"),
    ("[loop.noise]\nbeta_deg = inf", "[loop.noise].beta_deg", "finite"),
    ("[loop.noise]\nyaw = 0.1", "[loop.noise].yaw", "allowed in [loop.noise]: beta_deg"),
    ("[loop.bias]\ne_m = nan", "[loop.bias].e_m", "finite"),
    ("[vehicle]\nsteer_tau_s = -0.1", "[vehicle].steer_tau_s", "in [0, 10]"),
    ("[vehicle]\ntorque_tau_s = nan", "[vehicle].torque_tau_s", "finite"),
    ("[vehicle]\nsteer_rate_limit_radps = 0", "[vehicle].steer_rate_limit_radps", "> 0"),
    ("[vehicle]\nsteer_rate_limit_radps = inf", "[vehicle].steer_rate_limit_radps", "finite"),
])
def test_bad_loop_and_actuator_values_name_the_key_and_what_is_allowed(section, key, fragment):
    with pytest.raises(SpecError) as err:
        parse_campaign(SPEC + section, "x.toml")
    assert str(err.value).startswith(f"x.toml: {key}: ") and fragment in str(err.value)
    assert "\n" not in str(err.value)


@pytest.mark.parametrize("args, fragment", [
    (["--latency", "-0.01"], "Error: --latency "),
    (["--latency", "0.0105"], "whole number of 1 ms plant steps"),
    (["--latency", "1.5"], "in [0, 1)"),
    (["--jitter", "uniform:-0.001:0.002"], "must not reach below 0 s"),
    (["--jitter", "gauss:1:2"], "uniform:LOW:HIGH or normal:MEAN:SD"),
    (["--noise", "yaw=0.1"], "unknown channel 'yaw'; allowed: beta_deg"),
    (["--noise", "beta_deg=-0.3"], "Error: --noise "),
    (["--bias", "e_m=nan"], "Error: --bias "),
    (["--vehicle", "steer_rate_limit_radps=inf"], "must be finite"),
    (["--vehicle", "steer_tau_s=-1"], "in [0, 10]"),
])
def test_simulate_refuses_bad_loop_options_in_one_line(args, fragment):
    from typer.testing import CliRunner

    from drifteval.cli import app

    res = CliRunner().invoke(app, ["simulate", "--controller", "esc", *args])
    assert res.exit_code == 2 and fragment in res.output
    assert len(res.output.strip().splitlines()) == 1 and "Traceback" not in res.output


def test_simulate_with_latency_and_noise_writes_the_loop_into_the_trace(tmp_path):
    from typer.testing import CliRunner

    from drifteval.cli import app
    from drifteval.sim.closed_loop import read_trace

    trace = tmp_path / "t.parquet"
    res = CliRunner().invoke(app, ["simulate", "--controller", "esc", "--speed", "20",
                                   "--no-ice", "--latency", "0.02", "--noise", "e_m=0.03",
                                   "--loop-seed", "4", "--trace", str(trace), "--json"])
    assert res.exit_code == 0, res.output
    frame, scenario = read_trace(trace)
    assert scenario.loop == LoopConfig(latency_s=0.02, noise={"e_m": 0.03}, seed=4)
    assert {"cmd_delta_rad", "meas_e_m"} <= set(frame.columns)
    assert 0.0 < np.std(frame["meas_e_m"] - frame["e_m"]) < 0.06


def test_the_held_command_brings_the_lagged_actuators_to_the_target_in_one_period():
    import jax.numpy as jnp

    from drifteval.vehicle.actuators import follow, held_command_for

    car = make_scenario("s2").vehicle.replace(steer_tau_s=0.08, torque_tau_s=0.12)
    a = np.array([0.01, 300.0, -10.0, -10.0, 0.0, 0.0])
    target = np.array([0.03, 500.0, -200.0, -200.0, -50.0, -50.0])
    c = held_command_for(car, a, target, 0.02)
    x = jnp.asarray(a)
    for _ in range(20):  # one 20 ms period of 1 ms plant steps under the held command
        x = follow(car, x, jnp.asarray(c), jnp.asarray(c), 1e-3)
    assert np.allclose(np.asarray(x), target, rtol=1e-9, atol=1e-9)
    ideal = held_command_for(make_scenario("s2").vehicle, a, target, 0.02)
    assert np.array_equal(ideal, target)


def test_the_mpc_inverts_a_known_steering_lag_where_planning_through_it_spins():
    car = make_scenario("s2").vehicle.replace(steer_tau_s=0.1)
    sc = make_scenario("s2", 25.0, distance_m=520.0, vehicle=car)
    comp = run(sc, "mpc")
    assert comp.status == "ok" and comp.metrics["max_abs_lat_err_m"] < 1.0
    plain = run(sc, "mpc", compensate_actuators=False)
    assert plain.metrics["max_abs_beta_deg"] > 90.0 or plain.metrics["max_abs_lat_err_m"] > 1.85


def test_the_docs_spec_without_its_loop_keeps_the_ids_it_had_before_the_loop_existed():
    from tests.helpers import digests

    doc = (__import__("pathlib").Path(__file__).parent.parent / "docs" / "interfaces.md")
    spec = doc.read_text().split("```toml\n")[1].split("```")[0]
    # [belief] and [loop] out (they stand together, before the arms)
    without = spec[: spec.index("[belief]")] + spec[spec.index("[arms.mpc-nodrift]"):]
    without = without[: without.index("[road]")] + without[without.index("[ice]"):]
    without = "\n".join(line for line in without.split("\n")  # and without roads and sides
                        if "side =" not in line and "e_m = [" not in line)
    assert digests(parse_campaign(without)) == (240, "0deefecaa5364b8903bbc21e",
                                                "1c0909efb51a8749efb823c4")
