"""Where a run starts and what bounds it: the initial plant state and input, the input limits,
the stop limits of :func:`drifteval.sim.period._integrate` and the cars' environments."""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from drifteval._jax import jax, jnp
from drifteval.scenario.scenarios import Scenario
from drifteval.sim import plant
from drifteval.vehicle import double_track as dt
from drifteval.vehicle import single_track
from drifteval.vehicle.params import VehicleParams


def initial_state(scenario: Scenario, params: VehicleParams | None = None) -> np.ndarray:
    """Plant state ``(15,)``: centred at ``e_ref_m`` at ``s0_m``, heading along the road at the
    initial speed, wheels rolling without slip, no load transfer. ``params``: None = the
    scenario's car."""
    params = scenario.vehicle if params is None else params
    key = (params, scenario.road, scenario.initial_speed_mps, scenario.e_ref_m, scenario.s0_m)
    try:
        x0 = _initial_state(*key)
    except TypeError:  # unhashable (a car with array fields): not memoised
        x0 = _initial_state.__wrapped__(*key)
    return x0.copy()


@lru_cache(maxsize=256)
def _initial_state(params: VehicleParams, road, v0: float, e_ref: float, s0: float) -> np.ndarray:
    """:func:`initial_state`, memoised (a dozen eager JAX operations; every run of a
    campaign at one speed with one car starts from the same state). Read-only: copy it."""
    x_st = single_track.steady_state(params, v0, e=e_ref, s=s0)
    X0, Y0 = road.frenet_to_xy(s0, e_ref)
    psi0 = float(road.heading(s0))
    x0 = np.asarray(dt.from_single_track(params, x_st, float(X0), float(Y0), psi0), dtype=float)
    x0.setflags(write=False)
    return x0


def initial_input(scenario: Scenario, params: VehicleParams | None = None) -> np.ndarray:
    """Plant input ``(6,)`` applied before the first command: straight wheels, engine torque
    balancing the drag at the initial speed (cruising)."""
    params = scenario.vehicle if params is None else params
    v0 = scenario.initial_speed_mps
    u = np.zeros(dt.NU)
    u[1] = min(-single_track.drag_force(params, v0, np) * params.R_r, params.tau_eng_max)
    return u


def input_limits(params: VehicleParams) -> tuple[np.ndarray, np.ndarray]:
    """Per-component plant input bounds ``(lo, hi)``, each ``(6,)`` (brakes per wheel = half
    the axle limit)."""
    bf, br = 0.5 * params.tau_brake_f_max, 0.5 * params.tau_brake_r_max
    lo = np.array([-params.delta_max, 0.0, -bf, -bf, -br, -br])
    hi = np.array([params.delta_max, params.tau_eng_max, 0.0, 0.0, 0.0, 0.0])
    return lo, hi


def input_limits_jax(params: VehicleParams):
    """:func:`input_limits` of a traced car (the device loop's)."""
    bf, br = 0.5 * params.tau_brake_f_max, 0.5 * params.tau_brake_r_max
    zero = 0.0 * bf
    lo = jnp.stack([-params.delta_max, zero, -bf, -bf, -br, -br])
    hi = jnp.stack([params.delta_max, params.tau_eng_max, zero, zero, zero, zero])
    return lo, hi


def run_limits(scenario: Scenario) -> np.ndarray:
    """``lim`` of :func:`drifteval.sim.period._integrate` (order
    :data:`drifteval.sim.period._LIMITS`)."""
    road = scenario.road
    return np.array([scenario.s_end_m, scenario.abort_lat_err_m, scenario.e_ref_m,
                     road.left_edge_m, road.right_edge_m], dtype=float)


def car_envs(scenario: Scenario) -> plant.Env:
    """The cars' environments, friction stacked on a leading car axis (the ego first)."""
    frictions = [scenario.friction]
    if scenario.other is not None:
        frictions.append(scenario.other.friction(scenario.friction.base_mu))
    envs = [plant.make_env(scenario.road, f, e_ref_m=scenario.e_ref_m) for f in frictions]
    stacked = jax.tree_util.tree_map(lambda *a: np.stack([np.asarray(x) for x in a]),
                                     *[e.friction for e in envs])
    return plant.Env(np.asarray(envs[0].knots_s), np.asarray(envs[0].knots_kappa), stacked)
