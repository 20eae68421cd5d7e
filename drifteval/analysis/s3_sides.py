"""S3 from the solver's point of view: the cost of the best LEFT and the best RIGHT escape.

The paper's MPC escapes the oncoming car to the right, off the road (6.3 m off, 53 deg of
sideslip); drifteval's escapes to the left, through the oncoming lane. Which side
the real-time iteration ends up on depends on the plan it is warm-started from, so the question
"would the right escape have been better?" is answered here by solving the MPC's own OCP
(:mod:`drifteval.control.mpc.ocp`, paper eq. (5)) from the same measured state with each side
forced, and comparing the two optimal costs.

Method, at each instant ``t`` of a window around the decision (:func:`compare_sides`):

1. The closed loop of the scenario is run once with the MPC wrapped in a recorder
   (:class:`RecordingMPC`), which keeps at every control step the measured single-track state
   ``x: (9,)``, the measured input ``u: (4,)``, the stage data ``P: (N+1, NP)`` with the other
   car's predicted circles (the MPC's own obstacle prediction) and the plan ``Z: (N+1, 13)`` the
   MPC sent. Nothing of the MPC is changed.
2. The threat instant ``t_decision`` is the first control step at which the previous plan,
   under the new prediction, has a collision cost; the window runs from it to the closest
   approach of the closed loop, every ``every_s``.
3. For each side (:func:`solve_side`): a guide phase (SQP on the OCP with a strong lane
   reference one circle diameter beside the other car's predicted circles on that side, at the
   passing stages), then SQP on the MPC's own OCP with ONE extra constraint family, the
   homotopy class: at every stage whose planned ``s`` is within :data:`PASS_WINDOW_M` of the
   other car's predicted ``s``, the ego's ``e`` lies right of both of its predicted circle
   centres (``side = "right"``) or left of them (``"left"``). The separation itself is left to
   the cost (collision and road penalties), as in the MPC; the bound only keeps the side. Both
   phases take the MPC's own steps (``ocp.linearise`` -> OSQP, full steps with its
   Levenberg-Marquardt diagonal), up to :data:`SQP_ITERS` iterations. Each side is followed
   through the window like an MPC committed to it: at every instant the better of the SQP from
   the MPC's warm start and from that side's previous plan (shifted) is kept.
   Reported: the cost of eq. (5) of that plan (``ocp.cost``) split by term, whether the side
   bound is active, the largest scaled dynamics defect, the plan's extremes. Caveat: the SQP
   does not reach a KKT point on drifting plans (the stiff rear-wheel-speed states keep scaled
   defects of order 1, as in the MPC's own real-time plans); costs are compared as the MPC
   sees them, and differences of less than a factor of ~1.5 mean nothing.

``drifteval analyze sides`` runs :func:`compare_sides` for each car asked and prints
:func:`side_costs` and :func:`summary_table`; :func:`drifteval.plots.s3_sides.plot_costs`
draws the costs (its ``--plot``).

The cost terms (per stage, summed over the horizon; :func:`drifteval.control.mpc.ocp.stage_residual`):
``path`` W_e (e - e_ref)^2, ``speed`` W_V (V - V_ref)^2, ``heading`` W_dphi dphi^2, ``input``
u'Ru, ``rate`` udot'S udot, ``road`` W_road (circle penetration beyond an edge)^2,
``collision`` W_collision (penetration into the other car's circles)^2, ``beta`` the optional
sideslip bound.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd

from drifteval.vehicle import single_track as st

SIDES = ("left", "right")
SQP_ITERS = 150
SQP_STEP_TOL = 1e-4  # scaled step inf-norm
PASS_WINDOW_M = 6.0  # |s_ego - s_other| below which a stage is "passing" (two circle pairs)
GUIDE_WEIGHT = 40.0  # W_e multiplier of the guide phase (beats W_road = 100 over a 3 m shift)
OSQP_SETTINGS = dict(eps_abs=1e-5, eps_rel=1e-5, max_iter=50_000, polishing=True,
                     verbose=False, scaling=10, adaptive_rho=True)
TERMS = ("path", "speed", "heading", "input", "rate", "road", "collision", "beta")


# -- recording the closed loop ------------------------------------------------------------------


@dataclass
class Snapshot:
    t_s: float
    x: np.ndarray  # (9,) measured single-track state
    u: np.ndarray  # (4,) measured single-track input
    P: np.ndarray  # (N+1, NP) stage data with the other car's prediction
    Z: np.ndarray  # (N+1, 13) the plan the MPC sent
    threat_cost: float  # collision cost of the previous plan under this prediction


class RecordingMPC:
    """The registry's MPC, unchanged, with a record of every step (:class:`Snapshot`)."""

    name = "mpc"
    namespace = "mpc"  # the MPC's own columns

    def __init__(self, scenario, **options: Any) -> None:
        from drifteval.control.mpc.controller import make_mpc

        self.inner = make_mpc(scenario, **options)
        self.snapshots: list[Snapshot] = []

    def init(self, scenario):
        return self.inner.init(scenario)

    def step(self, state, meas):
        from drifteval.control.mpc.controller import plant_to_st_input

        P = state.P if state.obstacle is None else state.obstacle(state.P, meas)
        prev = None if state.Z is None else np.array(state.Z)
        cmd, state, info = self.inner.step(state, meas)
        threat = 0.0 if prev is None else term_costs(self.inner.mp, prev, P)["collision"]
        self.snapshots.append(Snapshot(
            t_s=float(meas.t), x=np.asarray(meas.x_st, float).copy(),
            u=plant_to_st_input(np.asarray(meas.u_applied, float)), P=P.copy(),
            Z=np.array(state.Z), threat_cost=float(threat)))
        return cmd, state, info

    def summary(self, state):
        return self.inner.summary(state)


def record(scenario, **mpc_options: Any) -> tuple[Any, RecordingMPC]:
    """Run the MPC on ``scenario`` (closed loop, :func:`drifteval.sim.closed_loop.run`) and
    return ``(outcome, recorder)``."""
    from drifteval.sim.closed_loop import run

    rec = RecordingMPC(scenario, **mpc_options)
    outcome = run(scenario, rec, trace_every=1)
    return outcome, rec


# -- the OCP with a side forced ---------------------------------------------------------------


def term_costs(mp, Z: np.ndarray, P: np.ndarray, edges=None) -> dict[str, float]:
    """The cost of eq. (5) of plan ``Z`` split by term (module docstring); their sum is
    ``ocp.cost(mp, Z, P)``. ``edges``: the road's ``(left, right)`` [m] (None: the paper's)."""
    from drifteval._jax import jax

    from drifteval.control.mpc import ocp

    edges = ocp.PAPER_EDGES_M if edges is None else edges
    res = np.asarray(jax.vmap(lambda z, p: ocp.stage_residual(mp, z, p, edges))(Z, P)) ** 2
    udot = np.diff(Z[:, ocp.NX:], axis=0) / mp.dt_s
    rate = float(np.sum(np.asarray(ocp.rate_weights(mp)) * udot**2))
    return {"path": float(res[:, 0].sum()), "speed": float(res[:, 1].sum()),
            "heading": float(res[:, 2].sum()), "input": float(res[:, 3:7].sum()),
            "rate": rate, "road": float(res[:, 7:11].sum()),
            "collision": float(res[:, 11:15].sum()), "beta": float(res[:, 15:].sum())}


def obstacle_centres(mp, P: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The other car's predicted circle centres per stage: ``(s, e_min, e_max)``, ``(N+1,)``
    each (s of the centre, and the lower and upper ``e`` of its two circles); NaN where the
    collision cost is off."""
    from drifteval.control.mpc.ocp import P_OBS_E, P_OBS_ON, P_OBS_S, P_OBS_THETA

    on = P[:, P_OBS_ON] > 0.5
    offs = np.array([mp.circle_offset_m, -mp.circle_offset_m])
    e_c = P[:, P_OBS_E, None] + offs[None, :] * np.sin(P[:, P_OBS_THETA, None])
    s = np.where(on, P[:, P_OBS_S], np.nan)
    return s, np.where(on, e_c.min(1), np.nan), np.where(on, e_c.max(1), np.nan)


def _side_rows(mp, Z: np.ndarray, P: np.ndarray, side: str):
    """Stages that pass the other car and the bound on their ``e``: ``(stages, lo, hi)``."""
    s_o, e_lo, e_hi = obstacle_centres(mp, P)
    s_ego = Z[:, st.IS]
    passing = np.flatnonzero(np.isfinite(s_o) & (np.abs(s_ego - s_o) < PASS_WINDOW_M))
    passing = passing[passing > 0]  # stage 0 is the measurement
    if side == "right":
        return passing, np.full(len(passing), -np.inf), e_lo[passing]
    return passing, e_hi[passing], np.full(len(passing), np.inf)


def _guide_data(mp, Z: np.ndarray, P: np.ndarray, side: str) -> np.ndarray:
    """Stage data whose lane reference puts the ego one circle diameter beside the other car's
    predicted circles, on ``side``, at the passing stages (step 2 of :func:`solve_side`)."""
    from drifteval.control.mpc.ocp import P_EREF

    rows, lo, hi = _side_rows(mp, Z, P, side)
    P = np.array(P, dtype=float)
    if len(rows):
        gap = 2.0 * mp.circle_radius_m
        P[rows, P_EREF] = hi - gap if side == "right" else lo + gap
    return P


@dataclass
class SidePlan:
    side: str
    cost: float
    terms: dict[str, float]
    converged: bool
    iterations: int
    bound_active: bool  # the side bound binds at the solution
    max_defect: float  # scaled dynamics defect at the solution
    max_off_road_m: float  # farthest planned circle edge beyond a road edge
    min_e_m: float
    max_e_m: float
    max_abs_beta_deg: float
    status: str = "ok"
    Z: np.ndarray | None = field(default=None, repr=False)


def _sqp(ocp_obj, Z, P, x, u, side: str | None, iters: int, merit_search: bool = True):
    """SQP from a consistent plan ``Z`` with a Levenberg-Marquardt step control on the l1
    merit ``J + nu sum |scaled defects|`` (Nocedal & Wright 18.3; ``nu`` kept above 1.5 x the
    largest multiplier of the dynamics rows): the QP step with the LM diagonal ``lam * I``
    (the MPC's own ``sqp_lm_reg`` diagonal rescaled to ``lam``) is taken when it lowers the
    merit, then ``lam`` shrinks; else ``lam`` grows. ``side``: keep ``e`` on that side of the
    other car at the passing stages (linear bounds in the QP); None: no bound.
    Returns ``(Z, converged, iterations, status)``."""
    import osqp
    import scipy.sparse as sp

    from drifteval.control.mpc.ocp import D_STAGE, NX, NZ

    mp = ocp_obj.mp
    S = ocp_obj.structure
    D = np.tile(D_STAGE, mp.N + 1)
    n_dyn = mp.N * NX
    lm_base = mp.sqp_lm_reg if mp.sqp_lm_reg > 0 else 1.0
    lam, nu = (1.0 if merit_search else lm_base), 10.0

    def merit(Zc):
        d = np.abs(np.asarray(ocp_obj.jitted_defects(Zc)) / D_STAGE[None, :NX])
        return float(ocp_obj.jitted_cost(Zc, P)) + nu * float(d.sum()), float(d.max())

    n_it = 0
    for n_it in range(1, iters + 1):
        Px, q, Ax, lo, hi, _, _ = (np.asarray(a) for a in ocp_obj.jitted_linearise(Z, P, x, u))
        if side is None:
            rows, b_lo, b_hi = np.zeros(0, dtype=int), np.zeros(0), np.zeros(0)
        else:
            rows, b_lo, b_hi = _side_rows(mp, Z, P, side)
        extra = sp.csc_matrix((np.ones(len(rows)), (np.arange(len(rows)), rows * NZ + 8)),
                              shape=(len(rows), ocp_obj.n_var))
        A = sp.vstack([ocp_obj.csc("A", Ax), extra], format="csc")
        l_all = np.concatenate([lo, b_lo - Z[rows, 8]])
        u_all = np.concatenate([hi, b_hi - Z[rows, 8]])
        accepted, step, h_max = False, np.inf, np.inf
        for _ in range(16):
            Pv = Px + (lam / lm_base - 1.0) * S.P_lm
            qp = osqp.OSQP()
            qp.setup(P=ocp_obj.csc("P", Pv), q=q, A=A, l=l_all, u=u_all, **OSQP_SETTINGS)
            res = qp.solve(raise_error=False)
            if res.info.status_val not in (1, 2) or not np.all(np.isfinite(res.x)):
                lam *= 4.0
                continue
            nu = max(nu, 1.5 * float(np.max(np.abs(res.y[:n_dyn]))))
            phi, _ = merit(Z)
            Z_new = Z + (res.x * D).reshape(Z.shape)
            phi_new, h_max = merit(Z_new)
            if not merit_search or phi_new <= phi + 1e-10 * abs(phi):
                Z, accepted = Z_new, True
                step = float(np.max(np.abs(res.x)))
                if merit_search:
                    lam = max(lam / 3.0, 1e-4)
                break
            lam *= 4.0
        if not accepted:
            return Z, False, n_it, "no_descent"
        if step < SQP_STEP_TOL and h_max < 1e-4:
            return Z, True, n_it, "ok"
    return Z, False, n_it, "max_iter"


def solve_side(ocp_obj, Z0: np.ndarray, P: np.ndarray, x: np.ndarray, u: np.ndarray,
               side: str, *, iters: int = SQP_ITERS, guide_iters: int = 40,
               merit_search: bool = False) -> SidePlan:
    """Best plan on ``side`` of the other car from state ``x``, input ``u``:

    1. guide: SQP from the guess ``Z0`` on the OCP with a strong lane reference beside the
       other car on ``side`` (:func:`_guide_data`, ``W_e`` x :data:`GUIDE_WEIGHT`), so that the
       plan moves to that side;
    2. SQP on the MPC's own OCP (its weights and stage data) from there, with the side bound
       (module docstring). The reported cost is eq. (5) at the result.

    Both use the MPC's own step control (full steps with its Levenberg-Marquardt diagonal
    ``sqp_lm_reg``; ``merit_search``: an adaptive one on an l1 merit instead). Neither reaches
    a KKT point here: the stiff wheel-speed dynamics keep scaled defects of order 1 (tens of
    rad/s of wheel speed) in the rear-wheel states of drifting plans, as in the MPC's own
    real-time plans; ``max_defect`` says how far, and the plans are compared as the MPC sees
    them."""
    from drifteval.control.mpc.controller import get_ocp
    from drifteval.control.mpc.ocp import D_STAGE, NX

    if side not in SIDES:
        raise ValueError(f"side must be one of {', '.join(SIDES)}, got {side!r}")
    mp = ocp_obj.mp
    Z = np.array(Z0, dtype=float)
    Z[0, :NX], Z[0, NX:] = x, u
    guide = get_ocp(ocp_obj.vp, mp.replace(W_e=GUIDE_WEIGHT * mp.W_e), ocp_obj.knots_s,
                    ocp_obj.knots_kappa, ocp_obj.edges_m)
    Zg, _, _, _ = _sqp(guide, Z, _guide_data(mp, Z, P, side), x, u, None, guide_iters,
                       merit_search)
    Z, converged, n_it, status = _sqp(ocp_obj, Zg, P, x, u, side, iters, merit_search)
    active = False
    rows, b_lo, b_hi = _side_rows(mp, Z, P, side)
    if len(rows):
        gap = (b_hi - Z[rows, 8]) if side == "right" else (Z[rows, 8] - b_lo)
        active = bool(np.min(gap) < 1e-3)
    terms = term_costs(mp, Z, P, ocp_obj.edges_m)
    max_def = float(np.max(np.abs(np.asarray(ocp_obj.jitted_defects(Z)) / D_STAGE[None, :NX])))
    e, theta = Z[:, st.IE], Z[:, st.IDPHI] - Z[:, st.IBETA]
    offs = np.array([mp.circle_offset_m, -mp.circle_offset_m])
    e_c = e[:, None] + offs[None, :] * np.sin(theta[:, None])
    left, right = ocp_obj.edges_m
    off = float(max(0.0, np.max(np.maximum(e_c + mp.circle_radius_m - left,
                                            right - (e_c - mp.circle_radius_m)))))
    return SidePlan(side=side, cost=float(sum(terms.values())), terms=terms,
                    converged=converged, iterations=n_it, bound_active=active,
                    max_defect=max_def, max_off_road_m=off, min_e_m=float(e.min()),
                    max_e_m=float(e.max()),
                    max_abs_beta_deg=float(np.degrees(np.abs(Z[:, st.IBETA]).max())),
                    status=status, Z=Z)


def side_of_plan(mp, Z: np.ndarray, P: np.ndarray) -> str:
    """Which side of the other car a plan passes ("left", "right", or "none" if it never comes
    within :data:`PASS_WINDOW_M` of it)."""
    s_o, e_lo, e_hi = obstacle_centres(mp, P)
    near = np.isfinite(s_o) & (np.abs(Z[:, st.IS] - s_o) < PASS_WINDOW_M)
    if not near.any():
        return "none"
    mid = 0.5 * (e_lo + e_hi)
    return "left" if np.mean(Z[near, 8] - mid[near]) > 0 else "right"


# -- the comparison -----------------------------------------------------------------------------


@dataclass
class SidesResult:
    """``table``: one row per instant and side (``t_s, s_m, e_m, side, cost, <terms>,
    converged, bound_active, max_off_road_m, min_e_m, max_e_m, max_abs_beta_deg, mpc_side``);
    ``t_decision_s``; the closed-loop ``metrics``; ``plans``: ``{(t_s, side): SidePlan}``."""

    table: pd.DataFrame
    t_decision_s: float
    metrics: dict[str, Any]
    vehicle_preset: str = ""
    plans: dict = field(default_factory=dict, repr=False)
    recorder: Any = field(default=None, repr=False)


def compare_sides(scenario, *, times_s=None, every_s: float = 0.2, label: str = "",
                  iters: int = SQP_ITERS, **mpc_options: Any) -> SidesResult:
    """Cost of the best left and best right plan at each instant of ``times_s`` (module
    docstring); default: from the first step with a collision threat to the closest approach,
    every ``every_s``.

    Each side is followed through time like an MPC committed to it: its plan at an instant is
    the better (lower cost, on its side) of the SQP from the MPC's own warm start and from that
    side's plan of the previous instant, shifted."""
    from drifteval.control.mpc.controller import get_ocp, shift_plan

    outcome, rec = record(scenario, **mpc_options)
    snaps = rec.snapshots
    threatened = [sn for sn in snaps if sn.threat_cost > 0.0]
    if not threatened:
        raise ValueError("the MPC's plans never met the other car's prediction: no decision")
    t_threat = threatened[0].t_s
    if times_s is None:
        trace = outcome.trace
        t_pass = float(trace["t_s"].iloc[int(np.argmin(trace["clearance_m"].to_numpy()))])
        times_s = np.arange(t_threat, t_pass + 1e-9, every_s)
    mp, vp = rec.inner.mp, rec.inner.vp
    road = scenario.road
    ocp_obj = get_ocp(vp, mp, road.knots_s, road.knots_kappa,
                      (road.left_edge_m, road.right_edge_m))
    stage_shift = scenario.control_period_s / mp.dt_s
    records, plans = [], {}
    previous: dict[str, tuple[float, np.ndarray]] = {}
    for t in times_s:
        k = min(range(len(snaps)), key=lambda i: abs(snaps[i].t_s - t))
        sn = snaps[k]
        warm = shift_plan(snaps[k - 1].Z if k > 0 else sn.Z, stage_shift)
        mpc_side = side_of_plan(mp, sn.Z, sn.P)
        mpc_cost = float(sum(term_costs(mp, sn.Z, sn.P, ocp_obj.edges_m).values()))
        for side in SIDES:
            starts = [("mpc", warm)]
            if side in previous:
                t_prev, Z_prev = previous[side]
                starts.append(("own", shift_plan(Z_prev, (sn.t_s - t_prev) / mp.dt_s)))
            best = None
            for origin, Z0 in starts:
                plan = solve_side(ocp_obj, Z0, sn.P, sn.x, sn.u, side, iters=iters)
                plan.status = f"{plan.status} (from {origin})"
                on_side = side_of_plan(mp, plan.Z, sn.P) in (side, "none")
                if on_side and (best is None or plan.cost < best.cost):
                    best = plan
            if best is None:
                best = plan
            previous[side] = (sn.t_s, best.Z)
            plans[(sn.t_s, side)] = best
            records.append({"t_s": sn.t_s, "s_m": float(sn.x[st.IS]), "e_m": float(sn.x[st.IE]),
                            "side": side, "cost": best.cost, **best.terms,
                            "converged": best.converged, "iterations": best.iterations,
                            "bound_active": best.bound_active, "max_defect": best.max_defect,
                            "max_off_road_m": best.max_off_road_m, "min_e_m": best.min_e_m,
                            "max_e_m": best.max_e_m, "max_abs_beta_deg": best.max_abs_beta_deg,
                            "status": best.status, "mpc_side": mpc_side,
                            "mpc_plan_cost": mpc_cost})
    return SidesResult(table=pd.DataFrame.from_records(records), t_decision_s=float(t_threat),
                       metrics=dict(outcome.metrics), vehicle_preset=label, plans=plans,
                       recorder=rec)


def side_costs(res: SidesResult) -> pd.DataFrame:
    """Per instant: ``t_s, s_m, e_m, J_left, J_right, right_over_left, cheaper, mpc_side``,
    and the terms by which the two plans differ (``d_<term>`` = right minus left)."""
    t = res.table
    left = t[t["side"] == "left"].set_index("t_s")
    right = t[t["side"] == "right"].set_index("t_s")
    out = pd.DataFrame({"s_m": left["s_m"], "e_m": left["e_m"], "J_left": left["cost"],
                        "J_right": right["cost"], "mpc_side": left["mpc_side"],
                        "mpc_plan_cost": left["mpc_plan_cost"]})
    out["right_over_left"] = out["J_right"] / out["J_left"]
    out["cheaper"] = np.where(out["J_right"] < out["J_left"], "right", "left")
    for term in TERMS:
        out[f"d_{term}"] = right[term] - left[term]
    return out.reset_index()


def summary_table(results: dict[str, SidesResult]) -> pd.DataFrame:
    """One row per car (``results``: label -> result): when the threat appears, the instants at
    which the best right plan is cheaper than the best left one, the ratio at the threat and
    its extremes, which side the MPC took and what the closed loop did."""
    rows = []
    for label, res in results.items():
        c = side_costs(res)
        right_cheaper = c[c["cheaper"] == "right"]
        rows.append({
            "car": label, "t_threat_s": res.t_decision_s,
            "right_over_left_at_threat": float(c["right_over_left"].iloc[0]),
            "n_instants": len(c), "n_right_cheaper": len(right_cheaper),
            "t_right_cheaper_s": ", ".join(f"{v:.2f}" for v in right_cheaper["t_s"]),
            "min_right_over_left": float(c["right_over_left"].min()),
            "max_right_over_left": float(c["right_over_left"].max()),
            "mpc_sides": ", ".join(sorted(set(c["mpc_side"]))),
            "closed_loop_max_abs_beta_deg": res.metrics.get("max_abs_beta_deg"),
            "closed_loop_max_off_road_m": res.metrics.get("max_off_road_m"),
            "closed_loop_collided": res.metrics.get("collided"),
            "closed_loop_min_clearance_m": res.metrics.get("min_clearance_m"),
        })
    return pd.DataFrame.from_records(rows)
