"""The car is data: it travels with the scenario, and one compilation serves every car."""

import jax
import numpy as np
import pytest

from drifteval.control.base import Measurement
from drifteval.control.esc import ESCController
from drifteval.control.mpc import ocp as ocp_mod
from drifteval.control.mpc.controller import make_mpc
from drifteval.scenario.scenarios import Scenario, make_scenario
from drifteval.sim import closed_loop, device_loop, period
from drifteval.vehicle import double_track as dt
from drifteval.vehicle.params import (
    G,
    LC500,
    PRESETS,
    VehicleParamError,
    VehicleParams,
    preset,
)

C_R_SWEEP = (90e3, 100e3, 110e3, 122e3, 135e3)


def test_scenario_round_trips_its_car():
    car = LC500.replace(C_r=95e3, m=1800.0)
    scen = make_scenario("s2", 25.0, vehicle=car)
    back = Scenario.from_dict(scen.to_dict())
    assert back.vehicle == car and back == scen
    # a scenario stored without its car (an older trace) reads back as LC500
    old = scen.to_dict()
    del old["vehicle"]
    assert Scenario.from_dict(old).vehicle == LC500


def test_vehicle_hash_changes_with_any_field_only():
    assert LC500.hash() == VehicleParams().hash()
    hashes = {LC500.replace(**{name: getattr(LC500, name) * 1.01}).hash() for name in ("m", "C_r", "h_cg")}
    assert len(hashes) == 3 and LC500.hash() not in hashes


@pytest.mark.parametrize("field, value, words", [
    ("m", -5.0, "must be > 0"), ("f_eng", 1.5, "in [0, 1]"), ("C_f", float("nan"), "finite"),
    ("a", 0.0, "must be > 0"), ("delta_max", 2.0, "(0, 1.5]"),
])
def test_invalid_cars_are_refused_with_the_field_named(field, value, words):
    with pytest.raises(VehicleParamError, match=field) as err:
        make_scenario("s2", 25.0, vehicle=LC500.replace(**{field: value}))
    assert words in str(err.value) and err.value.field == field


def test_unknown_field_names_the_allowed_ones():
    with pytest.raises(VehicleParamError, match="allowed: m, I_z"):
        LC500.replace(mass=2000.0)


def test_presets_are_valid_understeering_cars():
    """Each preset passes its own checks and reads back from its JSON (which checks again), its
    static axle loads carry its weight, its body is longer than its wheelbase, and it
    understeers (K_us > 0: stable at every speed)."""
    for name, car in PRESETS.items():
        assert preset(name) is car and car.validate() is car
        assert VehicleParams.from_dict(car.to_dict()) == car
        assert car.Fz_front_static + car.Fz_rear_static == pytest.approx(car.m * G, rel=1e-12)
        assert car.body_length_m > car.L
        assert car.K_us > 0.0, name


def _compile_counts():
    """Compilations of the closed loop's period (host-side controllers), of its whole-run loop
    (device controllers: the ESC) and of the MPC linearisation."""
    lin = ocp_mod._compiled(32, 3.0)["linearise"]
    return (period.advance_period._cache_size(), device_loop._device_run._cache_size(),
            lin._cache_size())


class HostESC(ESCController):
    """The ESC through the per-period host path (no device policy)."""

    device_policy = None


def test_one_compilation_serves_a_five_car_sweep():
    """A sweep over 5 values of C_r in one process compiles the plant period, the device run
    and the MPC linearisation once: the car is traced data, not a static argument."""
    base = make_scenario("s2", 25.0, patches=(), distance_m=30.0)
    closed_loop.run(base, "esc")  # warm: compiles whatever this process has not yet
    closed_loop.run(base, HostESC(base.vehicle))
    ctl = make_mpc(base)
    x = closed_loop.initial_state(base)
    u = closed_loop.initial_input(base)
    state = ctl.init(base)
    ctl.step(state, Measurement(0.0, np.asarray(dt.to_single_track(LC500, x)), x, u))
    before = _compile_counts()
    with jax.log_compiles(True):
        for c_r in C_R_SWEEP:
            scen = base.replace(vehicle=LC500.replace(C_r=c_r))
            out = closed_loop.run(scen, "esc")
            assert out.status == "ok"
            assert closed_loop.run(scen, HostESC(scen.vehicle)).status == "ok"
            ctl = make_mpc(scen)
            assert ctl.vp.C_r == c_r
            state = ctl.init(scen)
            meas = Measurement(0.0, np.asarray(dt.to_single_track(scen.vehicle, x)), x, u)
            ctl.step(state, meas)
    assert _compile_counts() == before
    assert min(before) >= 1
