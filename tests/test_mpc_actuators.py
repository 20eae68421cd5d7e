"""The MPC plans with the actuators the car has: its steering rate limit and its lags.

- The plan respects a finite steering rate limit at every stage (the QP's rate rows), and the
  command each lagged input needs stays within the actuator's bounds (the command rows).
- With the limit, S2 at 25 m/s keeps its lane where the plan that ignores it departs.
- A car without a rate limit or lags gets the QP it always had: the same rows, the same pattern,
  the same bits with the options on and off. The options off are the MPC without them.
"""

import numpy as np
import pytest

from drifteval.control.base import Command
from drifteval.control.mpc.controller import MPCController, get_ocp, make_mpc
from drifteval.control.mpc.ocp import NX, P_EREF, P_VREF, ActuatorRows, structure
from drifteval.control.mpc.params import OPTIONS, MPCParams
from drifteval.control.mpc.sqp import SQPSolver
from drifteval.control.mpc import controller as mpc_controller
from drifteval.control.options import OptionError
from drifteval.scenario.friction import IcePatch
from drifteval.scenario.loop import LoopConfig
from drifteval.scenario.road import paper_road
from drifteval.scenario.scenarios import make_scenario
from drifteval.sim import closed_loop
from drifteval.vehicle import single_track as st
from drifteval.vehicle.actuators import (command_bounds, follow, held_command_for,
                                         held_command_within)
from drifteval.vehicle.params import LC500

ROAD = paper_road()
MP = MPCParams()
LAGS = MP.replace(plan_lags=True)  # the lag rows are off by default
# OSQP's tolerance on a row of the scaled step (eps_abs = eps_rel = 1e-3, the steering's
# scale 0.1 rad), with a margin: 2e-4 rad
TOL_RAD = 2.0 * MP.osqp_eps * 0.1


def _plans(car, mp=MP, n=12):
    """A cold plan from far left of the lane (the plan wants to steer hard), then ``n`` warm
    real-time replans from measurements off it (lateral and yaw disturbances): every plan ``Z``
    the solver returned, and the pinned input ``u_0`` of each."""
    ocp = get_ocp(car, mp, ROAD.knots_s, ROAD.knots_kappa)
    x0 = np.asarray(st.steady_state(car, 25.0, e=0.5, s=380.0))
    u0 = np.array([0.0, 300.0, 0.0, 0.0])
    Z = np.tile(np.concatenate([x0, u0]), (mp.N + 1, 1))
    Z[:, st.IS] = 380.0 + 25.0 * mp.dt_s * np.arange(mp.N + 1)
    P = np.zeros((mp.N + 1, 6))
    P[:, P_VREF], P[:, P_EREF] = 25.0, -1.85
    solver = SQPSolver(ocp)
    Z, info = solver.solve(Z, P, x0, u0, max_iters=15, step_tol=1e-6, osqp_max_iter=20000)
    assert info.status == "ok"
    plans = [Z]
    rng = np.random.default_rng(3)
    for _ in range(n):
        x = Z[0, :NX].copy()
        x[st.IE] += rng.normal(0, 0.3)
        x[st.IR] += rng.normal(0, 0.15)
        Z0 = Z.copy()
        Z0[0, :NX] = x
        Z, info = solver.solve(Z0, P, x, Z0[0, NX:], max_iters=1, step_tol=0.0)
        assert info.status == "ok"
        plans.append(Z)
    return ocp, plans


@pytest.mark.parametrize("lags", [False, True])
def test_the_plan_respects_the_steering_rate_limit_at_every_stage(lags):
    car = LC500.replace(steer_rate_limit_radps=0.6)
    if lags:
        car = car.replace(steer_tau_s=0.1, torque_tau_s=0.1)
    ocp, plans = _plans(car, LAGS)
    assert ocp.rows.steer_rate and ocp.rows.lagged == ((0, 1, 2, 3) if lags else ())
    step = 0.6 * MP.dt_s
    for Z in plans:  # stages 0..N: the first row bounds u_1 against the pinned u_0
        assert np.abs(np.diff(Z[:, NX])).max() <= step + TOL_RAD
    # the same problem without the rows plans steering the car cannot apply
    _, free = _plans(car, MP.replace(plan_steer_rate=False, plan_lags=False))
    assert max(np.abs(np.diff(Z[:, NX])).max() for Z in free) > 1.3 * step


def test_the_command_a_lagged_input_needs_stays_within_its_bounds():
    """The plan's inputs are the applied ones; the command that drives a lag along the plan's
    ramp, ``u_{i+1} + tau (u_{i+1} - u_i) / dt`` at the ramp's end, stays within the
    actuator's bounds: above all, no negative engine torque to make the torque fall faster than
    its lag lets it (the plan without the rows asks for one)."""
    car = LC500.replace(steer_tau_s=0.1, torque_tau_s=0.1)
    lo, hi = np.array([-car.delta_max, 0.0, -car.tau_brake_f_max, -car.tau_brake_r_max]), \
        np.array([car.delta_max, car.tau_eng_max, 0.0, 0.0])
    tol = 2.0 * MP.osqp_eps * np.array([0.1, 1000.0, 1000.0, 1000.0])

    def commands(Z):
        U = Z[:, NX:]
        return U[1:] + 0.1 / MP.dt_s * np.diff(U, axis=0)

    ocp, plans = _plans(car, LAGS)
    assert ocp.rows == ActuatorRows(False, (0, 1, 2, 3))
    for Z in plans:
        c = commands(Z)
        assert np.all(c >= lo - tol) and np.all(c <= hi + tol)
    _, free = _plans(car, MP.replace(plan_lags=False))
    assert min(commands(Z)[:, 1].min() for Z in free) < -50.0  # N m of engine torque


def test_with_a_0_6_radps_steering_rate_limit_s2_at_25_mps_ends_ok():
    sc = make_scenario("s2", 25.0)
    sc = sc.replace(vehicle=sc.vehicle.replace(steer_rate_limit_radps=0.6))
    out = closed_loop.run(sc, "mpc")
    assert out.status == "ok" and out.metrics["mpc_fallbacks"] == 0
    assert out.metrics["max_abs_lat_err_m"] < 1.0 and out.metrics["max_abs_beta_deg"] < 30.0
    # and the steering the car applied never moved faster than its limit
    delta, t = out.trace["delta_rad"].to_numpy(), out.trace["t_s"].to_numpy()
    assert np.all(np.abs(np.diff(delta)) <= 0.6 * np.diff(t) + 1e-9)


def test_at_0_3_radps_the_plan_with_the_limit_keeps_the_lane_where_the_plain_plan_departs():
    """S2's paper patches to 300 m (past the front patch): planning steering faster than the
    car can apply puts it 3.5 m off its lane (measured), planning with the limit 0.74 m."""
    sc = make_scenario("s2", 25.0, distance_m=300.0)
    sc = sc.replace(vehicle=sc.vehicle.replace(steer_rate_limit_radps=0.3))
    out = closed_loop.run(sc, "mpc")
    assert out.status == "ok" and out.metrics["max_abs_lat_err_m"] < 1.0
    plain = closed_loop.run(sc, "mpc", plan_steer_rate=False)
    assert plain.metrics["departed"] or plain.status != "ok"


def _ice(distance_m=100.0, **overrides):
    patches = (IcePatch("front", 40.0, 9.0), IcePatch("rear", 90.0, 11.0))
    return make_scenario("s2", 25.0, patches=patches, distance_m=distance_m, **overrides)


def _bits(out):
    timing = [k for k in out.metrics if "_ms" in k or k == "wall_time_s"]
    metrics = {k: v for k, v in out.metrics.items() if k not in timing}
    cols = [c for c in out.trace.columns if c != "mpc_solve_ms"]
    return repr(metrics), out.trace[cols].to_numpy().tobytes()


OFF = dict(plan_steer_rate=False, plan_lags=False)


def test_without_a_rate_limit_or_lags_the_qp_and_the_runs_are_unchanged():
    plain = get_ocp(LC500, MP.replace(**OFF), ROAD.knots_s, ROAD.knots_kappa)
    base = structure(MP.N, MP.sqp_lm_reg)  # the QP's structure as it is built without rows
    for car in (LC500, LC500.replace(steer_rate_limit_radps=np.inf)):
        ocp = get_ocp(car, MP, ROAD.knots_s, ROAD.knots_kappa)
        assert ocp.rows == ActuatorRows() and ocp.n_con == plain.n_con == base.n_con == 493
        S = ocp.structure
        for name in ("A_perm", "A_ind", "A_ptr", "P_perm", "P_ind", "P_ptr"):
            assert np.array_equal(getattr(S, name), getattr(base, name)), name
    # a car with lags but no rate limit: no rate rows, whatever plan_steer_rate says
    lagged = LC500.replace(steer_tau_s=0.1)
    a = get_ocp(lagged, LAGS, ROAD.knots_s, ROAD.knots_kappa)
    b = get_ocp(lagged, LAGS.replace(plan_steer_rate=False), ROAD.knots_s, ROAD.knots_kappa)
    assert a.rows == b.rows == ActuatorRows(False, (0,)) and a.n_con == b.n_con == 493 + 32
    # the compiled programs: the plain QP's keep their key, a QP with rows gets its own
    plain_tag = plain._fns["linearise"].tag
    assert plain_tag == f"N={MP.N},lm_reg={float(MP.sqp_lm_reg).hex()}"
    assert get_ocp(LC500, MP, ROAD.knots_s, ROAD.knots_kappa)._fns["linearise"].tag == plain_tag
    assert get_ocp(lagged, MP, ROAD.knots_s, ROAD.knots_kappa).rows == ActuatorRows()
    tags = {get_ocp(car, LAGS, ROAD.knots_s, ROAD.knots_kappa)._fns["linearise"].tag
            for car in (lagged, LC500.replace(steer_rate_limit_radps=0.6),
                        LC500.replace(steer_rate_limit_radps=0.6, torque_tau_s=0.1))}
    assert len(tags) == 3 and plain_tag not in tags
    # the same bits with the options on and off
    sc = _ice()
    assert _bits(closed_loop.run(sc, "mpc")) == _bits(closed_loop.run(sc, "mpc", **OFF))


class _TodaysMPC(MPCController):
    """The MPC's command as it was without the options: the first-order hold toward ``u^1``,
    unclipped, and the lags' plain inverse (the reference for the options off)."""

    def _command(self, state, Z, u_meas, u_applied, u_start):
        frac = min(state.period_s / self.mp.dt_s, 1.0)
        u_end = mpc_controller.st_to_plant_input(u_meas + frac * (Z[1, NX:] - u_meas))
        if self.mp.compensate_actuators and not self.vp.ideal_actuators:
            held = held_command_for(self.vp, u_applied, u_end, state.period_s)
            return Command(u_start=held, u_end=held)
        return Command(u_start=u_start, u_end=u_end)


def test_the_options_off_are_the_mpc_that_ignores_the_rate_limit_and_inverts_the_lags():
    car = LC500.replace(steer_rate_limit_radps=0.6, steer_tau_s=0.1, torque_tau_s=0.05)
    sc = _ice(distance_m=80.0, loop=LoopConfig(latency_s=0.02), vehicle=car)
    off = make_mpc(sc, **OFF)
    assert get_ocp(car, off.mp, ROAD.knots_s, ROAD.knots_kappa).n_con == 493
    today = _TodaysMPC(off.mp, car)
    assert _bits(closed_loop.run(sc, off)) == _bits(closed_loop.run(sc, today))
    # and the options on change the run
    assert _bits(closed_loop.run(sc, "mpc", plan_lags=True)) != _bits(closed_loop.run(sc, today))


def test_the_held_command_inverts_the_lag_and_the_rate_limit_and_stays_within_the_bounds():
    import jax.numpy as jnp

    car = LC500.replace(steer_tau_s=0.05, steer_rate_limit_radps=0.6, torque_tau_s=0.1)
    a = np.array([0.1, 300.0, 0.0, 0.0, 0.0, 0.0])

    def applied(c, n=20):  # one 20 ms period of 1 ms plant steps under the held command c
        x = jnp.asarray(a)
        for _ in range(n):
            x = follow(car, x, jnp.asarray(c), jnp.asarray(c), 1e-3)
        return np.asarray(x)

    target = a + np.array([0.011, 0.0, 0.0, 0.0, 0.0, 0.0])  # within 0.6 rad/s x 20 ms
    plain = held_command_for(car, a, target, 0.02)
    assert abs(applied(plain)[0] - target[0]) > 1e-4  # the rate limit clips its start
    within = held_command_within(car, a, target, 0.02)
    assert abs(applied(within)[0] - target[0]) < 5e-6
    # beyond the reach: full rate to the period's end, no farther
    far = held_command_within(car, a, a + np.array([0.1, 0, 0, 0, 0, 0]), 0.02)
    assert applied(far)[0] == pytest.approx(a[0] + 0.6 * 0.02, abs=1e-9)
    # the engine torque's inverse cannot be negative: clipped, the torque falls as the lag lets
    down = np.array([0.1, 0.0, 0.0, 0.0, 0.0, 0.0])
    lo, hi = command_bounds(car)
    assert held_command_for(car, a, down, 0.02)[1] < 0.0
    assert held_command_within(car, a, down, 0.02, bounds=(lo, hi))[1] == 0.0


def test_the_options_are_declared_bools_the_rate_rows_on_the_lag_rows_off():
    for name, default in (("plan_steer_rate", True), ("plan_lags", False)):
        option = next(o for o in OPTIONS if o.name == name)
        assert option.kind == "bool" and option.default is default and option.doc
        flipped = not default
        assert make_mpc(None, **{name: flipped}).mp == MPCParams(**{name: flipped})
        with pytest.raises(OptionError):
            make_mpc(None, **{name: 1.5})
