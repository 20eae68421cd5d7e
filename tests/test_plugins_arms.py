"""Bring your own controller, car and friction: plugins by import path, arms, the car
and the friction as campaign data, drawn per set; one line for each bad input."""

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from drifteval.analysis import stability
from drifteval.campaign.expand import expand, vehicle_set
from drifteval.campaign.spec import SpecError, parse_campaign
from drifteval.control.registry import ControllerError, make_controller, resolve
from drifteval.scenario.friction import IcePatch
from drifteval.scenario.scenarios import make_scenario
from drifteval.sim.closed_loop import read_trace, run, write_trace
from drifteval.vehicle.params import LC500

REPO = Path(__file__).resolve().parent.parent

PLUGIN = '''
import numpy as np
from drifteval.control.base import Command
from drifteval.control.options import Option
from drifteval.vehicle import double_track as dt


class Keeper:
    namespace = "keeper"  # its columns keep their names: keeper_steps, keeper_gain

    def __init__(self, scenario, gain):
        self.car, self.gain = scenario.vehicle, gain

    def init(self, scenario):
        return {"n": 0, "e_ref": scenario.e_ref_m}

    def step(self, state, meas):
        x = meas.x_plant
        u = np.zeros(6)
        u[0] = -self.gain * (x[dt.IE] - state["e_ref"]) - x[dt.ITHETA]
        u[1] = 0.45 * x[dt.IVX] ** 2 * self.car.R_r + 300.0
        if state["n"] == 3 and self.gain == 0.123:
            raise RuntimeError("plugin failure on purpose")
        return Command(meas.u_applied, u), {**state, "n": state["n"] + 1}, {"keeper_u0": u[0]}

    def summary(self, state):
        return {"keeper_steps": float(state["n"]), "keeper_gain": self.gain}


def make(scenario, **options):
    return Keeper(scenario, **options)


make.options = (Option("gain", "float", 0.05, low=0.0, doc="rad/m"),)


def not_a_controller(scenario):
    return object()


def raises(scenario):
    raise RuntimeError("no car for you")
'''

SPEC = """
[campaign]
name = "plugin"
seed = 5

[scenario]
kind = "s2"
distance_m = 60
base_mu = { uniform = [0.3, 0.5] }

[ice]
sets = 2
mu = { normal = [0.1, 0.02], clip = [0.05, 0.15] }
patches = [ { axle = "rear", start_m = 20, length_m = 10 } ]

[vehicle]
C_r = { uniform = [100e3, 130e3] }
m = [1900, 2048]

[arms.keeper]
controller = "keeper_plugin:make"
options = { gain = 0.08 }

[arms.keeper-broken]
controller = "keeper_plugin:make"
options = { gain = 0.123 }

[grid]
controller = ["keeper", "keeper-broken", "esc"]
v_ref_mps = [20]
"""


@pytest.fixture()
def plugin_dir(tmp_path, monkeypatch):
    """A package outside the drifteval tree, importable here and in spawned workers."""
    pkg = tmp_path / "plugins"
    pkg.mkdir()
    (pkg / "keeper_plugin.py").write_text(textwrap.dedent(PLUGIN))
    monkeypatch.syspath_prepend(str(pkg))
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(pkg), os.environ.get("PYTHONPATH", "")]))
    return pkg


def test_plugin_campaign_on_two_spawned_workers(tmp_path, plugin_dir):
    spec = tmp_path / "plugin.toml"
    spec.write_text(SPEC)
    results = tmp_path / "results"
    proc = subprocess.run(
        [sys.executable, "-m", "drifteval.cli", "run", str(spec), "--results", str(results),
         "--jobs", "2"], capture_output=True, text=True, timeout=600, env=os.environ.copy())
    from drifteval.campaign.store import CampaignStore

    rows = CampaignStore(results / "plugin").read_rows().to_pandas()
    assert len(rows) == 2 * 2 * 3, (proc.stdout, proc.stderr)
    keeper = rows[rows["arm"] == "keeper"]
    assert set(keeper["status"]) == {"ok"}
    # the plugin's summary keys reach the rows, with the arm's option
    assert (keeper["keeper_gain"] == 0.08).all() and (keeper["keeper_steps"] > 100).all()
    assert set(rows["controller"]) == {"keeper_plugin:make", "esc"}
    # a plugin whose step raises is an error row with its message; the campaign goes on
    broken = rows[rows["arm"] == "keeper-broken"]
    assert set(broken["status"]) == {"error"}
    assert broken["message"].str.contains("plugin failure on purpose").all()
    assert set(rows.loc[rows["arm"] == "esc", "status"]) == {"ok"}
    # the car and the friction are in every row; set i is one car and one friction for all arms
    for _, group in rows.groupby(["ice_set", "vehicle_m"]):
        assert group["vehicle_hash"].nunique() == 1 and len(group) == 3
        assert group["vehicle_C_r"].nunique() == 1 and group["base_mu"].nunique() == 1
        assert group["patch0_mu"].nunique() == 1
    assert rows["vehicle_C_r"].between(100e3, 130e3).all() and rows["base_mu"].between(0.3, 0.5).all()
    assert set(rows["vehicle_m"]) == {1900.0, 2048.0}
    assert rows["patch0_mu"].between(0.05, 0.15).all()


def _ids(text):
    return [r.run_id for r in expand(parse_campaign(text))]


def test_run_ids_change_when_and_only_when_the_car_or_friction_changes(plugin_dir):
    base = SPEC.replace('options = { gain = 0.123 }', 'options = { gain = 0.2 }')
    ids = _ids(base)
    assert len(set(ids)) == len(ids)
    assert _ids(base.replace('name = "plugin"', 'name = "renamed"')) == ids
    assert _ids(base.replace("[arms.keeper]", "[arms.keeper]\ndescription = 'x'")) == ids
    for change in ('m = [1900, 2050]', 'C_r = { uniform = [100e3, 131e3] }',
                   'base_mu = { uniform = [0.3, 0.51] }',
                   'mu = { normal = [0.1, 0.021], clip = [0.05, 0.15] }'):
        key = change.split(" =")[0]
        lines = [change if line.startswith(key + " =") else line for line in base.splitlines()]
        changed = _ids("\n".join(lines))
        assert len(set(changed) & set(ids)) < len(ids), change
    # a car field at its preset value is the same car: ids equal to a spec without [vehicle]
    no_car = base.replace("C_r = { uniform = [100e3, 130e3] }\nm = [1900, 2048]", "h_cg = 0.48")
    plain = no_car.replace("[vehicle]\nh_cg = 0.48\n", "")
    assert _ids(no_car) == _ids(plain)


def test_set_i_draws_the_same_car_for_every_arm_speed_and_set_count(plugin_dir):
    text = SPEC.replace("v_ref_mps = [20]", "v_ref_mps = [15, 20]")
    runs = expand(parse_campaign(text))
    by_set = {}
    for r in runs:
        car = json.loads(r.scenario_json)["vehicle"]
        key = (r.ice_set, car["m"])
        by_set.setdefault(key, set()).add(json.dumps(car, sort_keys=True))
    assert all(len(cars) == 1 for cars in by_set.values())
    more = parse_campaign(text.replace("sets = 2", "sets = 7"))
    fewer = parse_campaign(text)
    assert [vehicle_set(more, i) for i in range(2)] == [vehicle_set(fewer, i) for i in range(2)]
    assert vehicle_set(more, 0) != vehicle_set(more, 1)


def test_stability_reads_the_car_from_the_trace(tmp_path):
    car = LC500.replace(C_r=80e3, C_f=110e3)
    scen = make_scenario("s2", 25.0, patches=(), distance_m=120.0, vehicle=car)
    out = run(scen, "esc")
    path = write_trace(tmp_path / "t.parquet", out.trace, scen, controller="esc")
    trace, stored = read_trace(path)
    assert stored.vehicle == car
    table = stability.stability_table(trace, stored)
    X, U, kappa, mu_f, mu_r = stability.single_track_arrays(trace, stored)
    A, _ = stability.linearise(car, X, U, kappa, mu_f, mu_r)
    A0, _ = stability.linearise(LC500, X, U, kappa, mu_f, mu_r)
    want = stability.max_real_eig(A, stability.VEHICLE_STATES)
    np.testing.assert_allclose(table["max_real_eig_1ps"], want)
    assert np.max(np.abs(want - stability.max_real_eig(A0, stability.VEHICLE_STATES))) > 1e-3


@pytest.mark.slow
def test_the_beta_bounded_mpc_keeps_its_bound_on_the_rear_patch():
    # The MPC plans with mu 0.4 and cannot see the ice, so |beta| overshoots its bound in the
    # first moments on the patch, before any replan can act; 2 deg is that allowance.
    scen = make_scenario("s2", 25.0, patches=(IcePatch("rear", 415.0, 10.0, 0.1),), s0_m=330.0,
                         distance_m=220.0)
    free = run(scen, "mpc")
    bounded = run(scen, "mpc", beta_max_deg=8.0)
    assert free.status == bounded.status == "ok"
    assert free.metrics["max_abs_beta_deg"] > 12.0
    assert bounded.metrics["max_abs_beta_deg"] <= 8.0 + 2.0
    assert not bounded.metrics["departed"]


def _spec_error(text):
    with pytest.raises(SpecError) as err:
        parse_campaign(text, "x.toml")
    return str(err.value)


@pytest.mark.parametrize("old, new, words", [
    ("m = [1900, 2048]", "mass = 2000", "[vehicle].mass: unknown key; allowed in [vehicle]: preset, m,"),
    ("m = [1900, 2048]", 'm = "heavy"', "[vehicle].m: must be a number"),
    ("m = [1900, 2048]", "m = [1900, -5]", "[vehicle].m: every value must be > 0"),
    ("m = [1900, 2048]", "m = [1900, 1900]", "[vehicle].m: must not repeat a value"),
    ("m = [1900, 2048]", "f_eng = { uniform = [0.5, 1.2] }", "[vehicle].f_eng: the whole support must be in [0, 1]"),
    ("C_r = { uniform = [100e3, 130e3] }", "C_r = { normal = [1e5, 1e4] }", "[vehicle].C_r: the whole support must be > 0"),
    ("m = [1900, 2048]", 'preset = "lc600"', "[vehicle].preset: must be one of lc500"),
    ("m = [1900, 2048]", "body_length_m = 2.5", "[vehicle].body_length_m: vehicle body_length_m must exceed the wheelbase"),
    ('controller = "keeper_plugin:make"', 'controller = "no_such_module_xyz:make"', "module 'no_such_module_xyz' does not import"),
    ('controller = "keeper_plugin:make"', 'controller = "keeper_plugin:nothing"', "has no attribute 'nothing'"),
    ('controller = "keeper_plugin:make"\noptions = { gain = 0.08 }', 'controller = "keeper_plugin:not_a_controller"', "which has no init and no step method"),
    ('controller = "keeper_plugin:make"\noptions = { gain = 0.08 }', 'controller = "keeper_plugin:raises"', "raised RuntimeError: no car for you"),
    ('controller = "keeper_plugin:make"', 'controller = "lqr"', "unknown controller 'lqr'"),
    ("options = { gain = 0.08 }", "options = { gain = -1 }", "[arms.keeper].options.gain: must be a number in [0, inf)"),
    ("options = { gain = 0.08 }", "options = { gian = 1 }", "[arms.keeper].options.gian: unknown option"),
    ("options = { gain = 0.08 }", "options = { gain = 0.123 }", "arms 'keeper' and 'keeper-broken' are the same controller"),
    ('controller = ["keeper", "keeper-broken", "esc"]', 'controller = ["keeper", "esc", "esc"]', "[grid].controller: must not repeat a value"),
    ('controller = ["keeper", "keeper-broken", "esc"]', 'controller = ["keeper", "esc"]', "[arms.keeper-broken]: is not in [grid].controller"),
    ("[grid]", '[report]\nbaseline = "pid"\n\n[grid]', "[report].baseline: must be one of the arms keeper, keeper-broken, esc"),
    ("base_mu = { uniform = [0.3, 0.5] }", "base_mu = { uniform = [0.3, 2.5] }", "[scenario].base_mu: must be in (0, 1.5] over its whole support"),
    ("base_mu = { uniform = [0.3, 0.5] }", "base_mu = nan", "[scenario].base_mu: must be a finite number"),
])
def test_bad_car_friction_and_arms_are_named(plugin_dir, old, new, words):
    assert old in SPEC
    message = _spec_error(SPEC.replace(old, new, 1))
    assert message.startswith("x.toml: ") and "\n" not in message
    assert words in message, message


def test_registry_names_the_import_path_and_error(plugin_dir):
    with pytest.raises(ControllerError, match="keeper_plugin:raises raised RuntimeError"):
        make_controller("keeper_plugin:raises", make_scenario("s2"))
    assert [o.name for o in resolve("keeper_plugin:make").options] == ["gain"]
    assert resolve("mpc").relative_cost > resolve("esc").relative_cost


def test_shipped_example_controller_runs():
    sys.path.insert(0, str(REPO / "examples" / "stanley_lk"))
    try:
        spec = parse_campaign((REPO / "examples" / "stanley-vs-mpc-esc.toml").read_text())
        assert spec.arm_names == ("stanley", "mpc", "esc") and spec.baseline_arm == "esc"
        out = run(make_scenario("s2", 25.0, patches=(), distance_m=150.0), "stanley_lk:make_controller")
        assert out.status == "ok" and out.metrics["max_abs_lat_err_m"] < 0.5
        assert "stanley_max_abs_delta_rad" in out.metrics
    finally:
        sys.path.remove(str(REPO / "examples" / "stanley_lk"))
