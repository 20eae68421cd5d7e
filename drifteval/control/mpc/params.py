"""Weights, limits and timing of the drift-capable MPC (paper section III, eq. (5)).

Everything the MPC is tuned by lives here, with its reason. The cost per stage ``i = 0..N`` is

    W_e (e - e_ref)^2 + W_V (V - V_ref)^2 + W_dphi dphi^2 + u' R u + udot' S udot + J_safety,

``udot = (u^{i+1} - u^i) / dt``; ``J_safety`` is a quadratic penalty on the penetration of the
car's two circles beyond the road edges (``W_road``) and into another vehicle's circles
(``W_collision``, well above ``W_road``: a collision is worse than leaving the road). There is
no cost on sideslip or yaw rate: drifting must emerge. An optional soft bound on sideslip
(``beta_max_deg``, off by default) makes the drift-forbidding variant.
"""

from __future__ import annotations

import dataclasses

from drifteval._pytree import pytree_dataclass, static_field
from drifteval.control import options


@pytree_dataclass
class MPCParams:
    N: int = static_field(32)  # stages; paper section III
    dt_s: float = static_field(0.12)  # stage length; paper (96 m ahead at 25 m/s)
    mu_plan: float = 0.4  # the MPC always plans with the nominal snow friction (paper V-B)
    # Cost weights (per stage). Tuned on S1 (32 m/s) and S2 (25 m/s, paper patches) over
    # W_e in {1, 3, 5, 10} x W_V in {0.1, 0.03} (docs/models.md, "MPC tuning"): W_e = 5,
    # W_V = 0.03 is the first pair that slows below 28 m/s in S1 (the point-mass limit), holds S1 within
    # 0.15 m, and gives the smallest S2 errors; larger W_e changed S2 by < 2 cm.
    W_e: float = 5.0  # 1/m^2, lateral error from e_ref
    W_V: float = 0.03  # s^2/m^2, speed error
    W_dphi: float = 1.0  # 1/rad^2, velocity heading error
    R_delta: float = 0.1  # 1/rad^2
    R_tau: float = 1e-8  # 1/(N m)^2, engine and brake torques (1e-2 at 1 kN m)
    S_delta: float = 1.0  # s^2/rad^2, steering rate
    S_tau: float = 1e-8  # s^2/(N m)^2, torque rates
    W_road: float = 100.0  # 1/m^2, circle penetration beyond a road edge
    W_collision: float = 1000.0  # 1/m^2, circle penetration into another vehicle's circles
    # Optional sideslip bound |beta| <= beta_max_deg, as a soft constraint: a quadratic penalty
    # W_beta (|beta| - beta_max)^2 on the exceedance (an exact-penalty slack would need extra
    # QP variables; at 1e5 one degree over costs as much as 0.55 m of lateral error). 180 deg
    # (the default) never binds: drifting stays free to emerge, as in the paper. A bound of
    # e.g. 10 deg gives "the same MPC with drifting forbidden" (campaigns/drift-vs-nodrift.toml).
    beta_max_deg: float = 180.0  # deg, soft bound on |beta| (180 = off)
    W_beta: float = 1e5  # 1/rad^2, penalty on |beta| beyond beta_max_deg
    # Latency compensation: with a loop latency (scenario.loop), predict the measured state over
    # it with the model and the commands already sent, and plan from there (latency.py). Off:
    # plan from the measurement as if the command acted at once.
    compensate_latency: bool = static_field(True)
    # Actuator lags (the car's steer_tau_s, torque_tau_s): send the held command that brings
    # the lagged input to the plan's value at the period's end (the lag's exact inverse), so
    # the plan's first input move happens in the car. Off: send the plan's input as it is.
    compensate_actuators: bool = static_field(True)
    # The car's steering rate limit (steer_rate_limit_radps, when finite) in the plan: QP rows
    # |delta_{i+1} - delta_i| <= rate dt_s on every stage (ocp.py), the sent first move clipped
    # to what the steering can do in one period, and a held command (compensate_actuators)
    # that inverts the lag and the rate limit together. Without it the plan counts on steering
    # the car cannot apply, and on ice the car spins (docs/models.md, "The car's actuators in
    # the plan"). A car without a rate limit gets no rows (the same QP, bit for bit). Off: the
    # plan ignores the limit (the plant still applies it).
    plan_steer_rate: bool = static_field(True)
    # The actuator lags (steer_tau_s, torque_tau_s) in the plan, as an input filter: the plan's
    # inputs are the applied ones, and QP rows keep the command each lagged input needs to
    # follow the plan within the actuator's bounds (full steering lock; no negative engine
    # torque, so a torque cannot fall faster than its lag lets it); the held command that
    # inverts the lag (compensate_actuators) is clipped to those bounds, so that the latency
    # prediction sees the command the car gets. A car without lags gets no rows. Off (the
    # default): the plan takes every input change as reachable, the inverted command unclipped.
    # Off because the rows changed no run's outcome for the better and, with a torque lag, made
    # QPs fail where the plan without them did not (docs/models.md, "The car's actuators in the
    # plan").
    plan_lags: bool = static_field(False)
    # The car as two circles, from the 4.76 m x 1.92 m body (docs/design.md, "Parameters and
    # where they come from").
    circle_radius_m: float = 1.53
    circle_offset_m: float = 1.19  # m, circle centres ahead of and behind the CoM
    # Solver.
    # One SQP iteration per replan (real-time iteration, as acados SQP-RTI): on S2 at 25 m/s the
    # closed-loop metrics with 1, 2, 3 iterations and a tight solve (eps 1e-6, 8 iterations)
    # agree within 3 mm mean and 7 cm max lateral error (docs/models.md, "MPC tuning").
    sqp_iters: int = static_field(1)  # SQP iterations per replan in closed loop
    sqp_iters_cold: int = static_field(15)  # at the first solve of a run
    sqp_lm_reg: float = static_field(3.0)  # Levenberg-Marquardt weight on the scaled step
    sqp_step_tol: float = static_field(1e-3)  # stop when the scaled step's inf-norm is below
    osqp_eps: float = static_field(1e-3)  # OSQP eps_abs = eps_rel
    osqp_warm_duals: bool = static_field(True)  # warm-start OSQP's multipliers (primal: 0)
    # The cap bounds the replan's tail: with the settings below S2 at 15 and 20 m/s needs at
    # most 20 iterations, S1 at 32 m/s 40, S2 at 25 m/s about 120 for its p99.
    osqp_max_iter: int = static_field(100)  # OSQP iteration cap per QP (x10 at a cold start)
    # A run ends as solver_failed after this many failed replans in a row (each falls back to
    # the shifted previous plan): 25 periods = 0.5 s without a solution. None in paper-table1.
    max_consecutive_fallbacks: int = static_field(25)
    # OSQP's ADMM settings, chosen on S1 at 32 m/s and S2 at 25 m/s with bench mpc and replays of
    # those runs' QPs (docs/models.md, "MPC tuning"): OSQP 0.6's termination test (no duality
    # gap, which alone more than tripled S1's iterations), a fixed rho (adaptive rho drifted and
    # carried its rho into later replans, capping more QPs) and over-relaxation 1.4 (the same
    # residuals in fewer iterations than 1.6). The closed loop stays within the start-to-start
    # spread of a tight solve; tests/test_mpc_osqp.py compares single steps with the strictest.
    osqp_scaling: int = static_field(3)  # OSQP's Ruiz passes on top of ocp.D_STAGE
    osqp_rho: float = static_field(3.0)  # ADMM rho (fixed, adaptive rho off); 2-3 best on S1, S2
    osqp_adaptive_rho: bool = static_field(False)  # OSQP's adaptive rho (fixed interval, sqp.py)
    osqp_check_dualgap: bool = static_field(False)  # OSQP 1.x: also require the duality gap < eps
    osqp_check_termination: int = static_field(5)  # test the residuals every n iterations
    osqp_alpha: float = static_field(1.4)  # ADMM over-relaxation (OSQP's default 1.6)

    def replace(self, **changes) -> "MPCParams":
        return dataclasses.replace(self, **changes)

    def validated(self) -> "MPCParams":
        """Every field checked against :data:`OPTIONS` (type, finite, range); returns self.
        Not in ``__post_init__``: JAX rebuilds this class with tracers as its leaves."""
        for option in OPTIONS:
            option.check(getattr(self, option.name))
        return self


_W = {"low": 0.0}  # a weight: finite, >= 0
OPTIONS = options.from_dataclass(MPCParams, {
    "N": {"low": 2, "high": 200}, "dt_s": {"low": 0.0, "high": 1.0, "low_open": True},
    "mu_plan": {"low": 0.0, "high": 1.5, "low_open": True},
    "W_e": _W, "W_V": _W, "W_dphi": _W, "R_delta": _W, "R_tau": _W, "S_delta": _W, "S_tau": _W,
    "W_road": _W, "W_collision": _W, "W_beta": _W,
    "beta_max_deg": {"low": 0.0, "high": 180.0, "low_open": True},
    "circle_radius_m": {"low": 0.0, "high": 5.0, "low_open": True},
    "circle_offset_m": {"low": 0.0, "high": 5.0},
    "sqp_iters": {"low": 1, "high": 50}, "sqp_iters_cold": {"low": 1, "high": 200},
    "sqp_lm_reg": _W, "sqp_step_tol": {"low": 0.0, "low_open": True},
    "osqp_eps": {"low": 0.0, "high": 1.0, "low_open": True}, "osqp_warm_duals": {},
    "osqp_max_iter": {"low": 1, "high": 100_000}, "osqp_scaling": {"low": 0, "high": 100},
    "max_consecutive_fallbacks": {"low": 1, "high": 1_000_000},
    "osqp_rho": {"low": 0.0, "low_open": True}, "osqp_adaptive_rho": {},
    "osqp_check_dualgap": {}, "compensate_latency": {}, "compensate_actuators": {},
    "plan_steer_rate": {}, "plan_lags": {}, "osqp_check_termination": {"low": 1, "high": 1000},
    "osqp_alpha": {"low": 0.0, "high": 2.0, "low_open": True, "high_open": True},
})
"""The MPC's options (:mod:`drifteval.control.options`), from :class:`MPCParams`."""
