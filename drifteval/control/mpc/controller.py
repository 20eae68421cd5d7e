"""The drift-capable MPC as a closed-loop controller (protocol of :mod:`drifteval.control.base`).

Each replan (every control period, 20 ms by default): shift the previous plan forward in time by
the control period (linear interpolation between stages, the last stage held), pin
``(x^0, u^0) = (x_meas, u_meas)``, run ``sqp_iters`` SQP iterations, and send the plant the
first-order hold from ``u^0`` toward ``u^1`` over the control period, its steering move within
the car's rate limit and its lags inverted (``MPCController._command``; both are in the plan
too: :func:`drifteval.control.mpc.ocp.actuator_rows`). A failed QP falls back to the shifted
previous plan; the count and the longest run of consecutive fallbacks go into the
run's metrics. After ``max_consecutive_fallbacks`` fallbacks in a row the MPC has been flying
blind for that many periods: it raises :class:`SolverFailed` and the run ends with status
``solver_failed`` (:mod:`drifteval.sim.closed_loop`).
"""

from __future__ import annotations

from functools import lru_cache
from typing import Any, NamedTuple

import numpy as np

from drifteval.control.base import Command, Measurement
import drifteval.control.mpc.latency as latency
from drifteval.control.mpc.ocp import NP, NX, OCP, P_EREF, P_VREF, PAPER_EDGES_M
from drifteval.control.mpc.params import OPTIONS, MPCParams
from drifteval.control.options import check_all
from drifteval.control.mpc.sqp import STATUS_OK, SQPSolver
from drifteval.scenario.loop import PLANT_STEP_S
from drifteval.vehicle.actuators import command_bounds, held_command_for, held_command_within
from drifteval.vehicle import single_track as st
from drifteval.vehicle.params import LC500, VehicleParams

_OCP_CACHE: dict[tuple, OCP] = {}


def get_ocp(vp: VehicleParams, mp: MPCParams, knots_s, knots_kappa,
            edges_m=PAPER_EDGES_M) -> OCP:
    """The OCP of this car, tuning and road: its curvature knots and its edges ``(left, right)``
    [m] (the default: the paper's road); its compiled functions are shared by all."""
    edges_m = (float(edges_m[0]), float(edges_m[1]))
    key = (vp, mp, tuple(knots_s), tuple(knots_kappa), edges_m)
    if key not in _OCP_CACHE:
        if len(_OCP_CACHE) > 64:  # a parameter sweep in one worker: bound the memory
            _OCP_CACHE.clear()
        _OCP_CACHE[key] = OCP(vp, mp, tuple(map(float, knots_s)), tuple(map(float, knots_kappa)),
                              edges_m)
    return _OCP_CACHE[key]


def plant_to_st_input(u6):
    """Single-track input ``(4,)`` of a plant input ``(6,)``: axle brake = sum of its wheels."""
    return latency.plant_to_st(u6, xp=np)


def st_to_plant_input(u4):
    return np.array([u4[0], u4[1], 0.5 * u4[2], 0.5 * u4[2], 0.5 * u4[3], 0.5 * u4[3]])


@lru_cache(maxsize=16)
def _shift_weights(n: int, shift_stages: float):
    tau = np.minimum(np.arange(n) + shift_stages, n - 1)
    i0 = np.floor(tau).astype(int)
    i1 = np.minimum(i0 + 1, n - 1)
    frac = (tau - i0)[:, None]
    out = (i0, i1, 1.0 - frac, frac)
    for a in out:
        a.flags.writeable = False  # shared by every caller (cached)
    return out


def shift_plan(Z, shift_stages: float):
    """The plan ``Z: (N+1, 13)`` evaluated ``shift_stages`` stages later (hold past the end)."""
    i0, i1, w0, w1 = _shift_weights(Z.shape[0], float(shift_stages))
    return w0 * Z[i0] + w1 * Z[i1]


class ReplanRecord(NamedTuple):
    """Bookkeeping of one warm replan (the cold first solve of a run is not recorded)."""

    solve_ms: float
    sqp_iters: int
    osqp_iters: int
    t_lin_ms: float
    t_upd_ms: float
    t_qp_ms: float
    qp_capped: int
    rho_updates: int


class MPCState(NamedTuple):
    """The MPC's state between replans, immutable like the ESC's: ``step`` returns a new one.
    The OSQP object inside ``solver`` is the one side-effecting part, kept at the edge of
    otherwise pure steps: it holds the factorisation and the multipliers of the last QP."""

    solver: SQPSolver
    P: np.ndarray  # (N+1, NP) stage data
    period_s: float  # the control period (the plan shift per replan)
    obstacle: Any = None  # prediction hook for scenarios with another vehicle
    Z: np.ndarray | None = None  # current plan
    n_solves: int = 0
    fallbacks: int = 0
    consecutive_fallbacks: int = 0
    max_consecutive_fallbacks: int = 0
    log: tuple = ()  # replan records, newest first, as a linked list (record, older log)
    loop: Any = None  # the scenario's loop (drifteval.scenario.loop), for latency compensation
    compensator: latency.Compensator | None = None  # the commands sent (from the first step)
    k: int = 0  # control steps taken


def replan_log(state: MPCState) -> dict[str, np.ndarray]:
    """Every :class:`ReplanRecord` field over the run's warm replans, oldest first."""
    records = []
    log = state.log
    while log:
        records.append(log[0])
        log = log[1]
    records.reverse()
    return {name: np.array([getattr(r, name) for r in records], dtype=float)
            for name in ReplanRecord._fields}


class MPCController:
    name = "mpc"
    namespace = "mpc"  # its summary and info columns: mpc_* (drifteval.control.reports)

    def __init__(self, params: MPCParams | None = None, vehicle: VehicleParams = LC500):
        self.mp = params or MPCParams()
        self.vp = vehicle

    def init(self, scenario) -> MPCState:
        road = scenario.road
        ocp = get_ocp(self.vp, self.mp, road.knots_s, road.knots_kappa,
                      (road.left_edge_m, road.right_edge_m))
        P = np.zeros((self.mp.N + 1, NP))
        P[:, P_VREF] = scenario.v_ref_mps
        P[:, P_EREF] = scenario.e_ref_m
        obstacle = None
        if getattr(scenario, "other", None) is not None:  # S3: predict the other car (V-C)
            from drifteval.control.mpc.obstacle import ObstaclePredictor

            obstacle = ObstaclePredictor(road, self.mp.N, self.mp.dt_s)
        loop = getattr(scenario, "loop", None)
        if loop is not None and loop.latency_s > self.mp.N * self.mp.dt_s:
            raise ValueError(f"mpc: the loop latency {loop.latency_s:g} s exceeds the horizon "
                             f"N dt_s = {self.mp.N * self.mp.dt_s:g} s")
        return MPCState(solver=SQPSolver(ocp), P=P, period_s=float(scenario.control_period_s),
                        obstacle=obstacle, loop=loop if self.mp.compensate_latency else None)

    def _cold_guess(self, x, u):
        """Hold the measured state and input, advancing ``s`` at the current speed."""
        N, dt = self.mp.N, self.mp.dt_s
        Z = np.tile(np.concatenate([x, u]), (N + 1, 1))
        Z[:, st.IS] = x[st.IS] + x[st.IV] * dt * np.arange(N + 1)
        return Z

    def step(self, state: MPCState, meas: Measurement):
        mp = self.mp
        x = np.asarray(meas.x_st, dtype=float)
        u_applied = np.asarray(meas.u_applied, dtype=float)
        comp = state.compensator
        if comp is None and state.loop is not None:  # the first step: the initial input acts
            n_sub = int(round(state.period_s / PLANT_STEP_S))
            comp = latency.make(state.loop, self.vp.ideal_actuators, n_sub, u_applied)
        u_start = u_applied
        if comp is not None:  # plan from the state and input at the instant the command acts
            x, u_applied, u_start = latency.predict(comp, latency.model_of(state.solver.ocp),
                                                    x, u_applied, state.k)
        u_meas = plant_to_st_input(u_applied)
        cold = state.Z is None
        guess = self._cold_guess(x, u_meas) if cold else shift_plan(
            state.Z, state.period_s / mp.dt_s
        )
        guess[0, :NX], guess[0, NX:] = x, u_meas
        P = state.P if state.obstacle is None else state.obstacle(state.P, meas)
        Z, info = state.solver.solve(
            guess, P, x, u_meas,
            max_iters=mp.sqp_iters_cold if cold else mp.sqp_iters,
            step_tol=mp.sqp_step_tol,
            osqp_max_iter=10 * mp.osqp_max_iter if cold else mp.osqp_max_iter,
        )
        fallback = info.status != STATUS_OK and info.sqp_iters == 0
        consecutive = state.consecutive_fallbacks + 1 if fallback else 0
        if consecutive >= mp.max_consecutive_fallbacks:
            raise SolverFailed(f"{consecutive} consecutive failed replans (last QP: {info.status}, "
                               f"OSQP {', '.join(info.osqp_status[-1:]) or '-'})")
        log = state.log
        if not cold:  # the first solve of a run is a cold start, reported apart
            record = ReplanRecord(
                1e3 * info.t_total_s, info.sqp_iters, info.osqp_iters, 1e3 * info.t_linearise_s,
                1e3 * info.t_update_s, 1e3 * info.t_solve_s, info.qp_capped, info.rho_updates,
            )
            log = (record, log)
        new = state._replace(
            Z=guess if fallback else Z,
            n_solves=state.n_solves + 1,
            fallbacks=state.fallbacks + int(fallback),
            consecutive_fallbacks=consecutive,
            max_consecutive_fallbacks=max(state.max_consecutive_fallbacks, consecutive),
            log=log,
            k=state.k + 1,
        )
        cmd = self._command(state, new.Z, u_meas, u_applied, u_start)
        if comp is not None:
            new = new._replace(compensator=latency.sent(comp, state.k, cmd.u_start, cmd.u_end))
        diag = {
            "mpc_solve_ms": 1e3 * info.t_total_s,
            "mpc_sqp_iters": float(info.sqp_iters),
            "mpc_osqp_iters": float(info.osqp_iters),
            "mpc_fallback": float(fallback),
            "mpc_cost": info.cost,
        }
        if state.loop is not None:  # the state planned from (predicted at the command's action)
            diag.update(mpc_plan_r_radps=x[st.IR], mpc_plan_beta_rad=x[st.IBETA],
                        mpc_plan_V_mps=x[st.IV], mpc_plan_s_m=x[st.IS], mpc_plan_e_m=x[st.IE])
        return cmd, new, diag

    def _command(self, state: MPCState, Z, u_meas, u_applied, u_start) -> Command:
        """The command of the plan ``Z``: the first-order hold from ``u^0 = u_meas`` toward
        ``u^1`` over one control period, as a held command that inverts the actuators' lags
        where the MPC compensates them."""
        mp, rows, period = self.mp, state.solver.ocp.rows, state.period_s
        frac = min(period / mp.dt_s, 1.0)
        move = frac * (Z[1, NX:] - u_meas)
        if rows.steer_rate:  # no farther than the steering can go in a period (the plan's
            # first stage respects the rate to within OSQP's tolerance; a fallback's shifted
            # plan need not start at the input applied now)
            reach = self.vp.steer_rate_limit_radps * period
            move[0] = min(max(move[0], -reach), reach)
        u_end = st_to_plant_input(u_meas + move)
        if not (mp.compensate_actuators and not self.vp.ideal_actuators):
            return Command(u_start=u_start, u_end=u_end)
        if rows.steer_rate or rows.lagged:
            held = held_command_within(self.vp, u_applied, u_end, period, rate=rows.steer_rate,
                                       bounds=command_bounds(self.vp) if rows.lagged else None)
        else:
            held = held_command_for(self.vp, u_applied, u_end, period)
        return Command(u_start=held, u_end=held)

    def summary(self, state: MPCState) -> dict[str, float]:
        log = replan_log(state)
        ms = log["solve_ms"] if log["solve_ms"].size else np.array([np.nan])
        mean = lambda a: float(np.mean(a)) if a.size else 0.0  # noqa: E731
        return {
            "mpc_solve_ms_median": float(np.median(ms)),
            "mpc_solve_ms_p99": float(np.percentile(ms, 99)),
            "mpc_solve_ms_max": float(np.max(ms)),
            "mpc_fallbacks": int(state.fallbacks),
            "mpc_max_consecutive_fallbacks": int(state.max_consecutive_fallbacks),
            "mpc_sqp_iters_mean": mean(log["sqp_iters"]),
            "mpc_osqp_iters_mean": mean(log["osqp_iters"]),
        }


class SolverFailed(RuntimeError):
    """The MPC cannot go on; its ``status`` is the run's (a failed run is a row with a status,
    not an exception that ends the campaign)."""

    status = "solver_failed"


def make_mpc(scenario=None, **options) -> MPCController:
    """Registry factory: ``options`` are :class:`MPCParams` fields (weights, solver settings);
    ``params`` is the car the MPC models (None: ``scenario.vehicle``)."""
    vehicle = options.pop("params", None) or options.pop("vehicle", None)
    if vehicle is None:
        vehicle = scenario.vehicle if scenario is not None else LC500
    values = check_all(OPTIONS, options, where=" of mpc")
    return MPCController(MPCParams(**values).validated() if values else None, vehicle)


make_mpc.options = OPTIONS
make_mpc.relative_cost = 10.0  # run time relative to the ESC's (longest runs start first)
