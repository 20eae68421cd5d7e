"""SQP over OSQP for the MPC's OCP (Nocedal & Wright ch. 18; osqp-python's update pattern).

One :class:`SQPSolver` per controller: OSQP is set up once with the fixed sparsity pattern of
:class:`~drifteval.control.mpc.ocp.OCP` and afterwards only updated
(``update(Px=, Ax=, q=, l=, u=)``), warm-started from the previous solution. Every solve returns
an :class:`SQPInfo`: iterations, OSQP iterations, status and where the time went.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import osqp

from drifteval.control.mpc.ocp import OCP, D_STAGE, split_packed

# OSQP 1.x status values (osqp.ext_builtin.osqp_status_type)
OSQP_SOLVED, OSQP_SOLVED_INACCURATE, OSQP_MAX_ITER_REACHED = 1, 2, 7
MAX_ACCEPTED_PRIM_RES = 0.05  # scaled units: 5 cm, 0.05 rad, 50 N m, 0.5 m/s
STATUS_OK = "ok"
STATUS_QP_FAILED = "qp_failed"
STATUS_NONFINITE = "nonfinite"


@dataclass
class SQPInfo:
    status: str = STATUS_OK
    sqp_iters: int = 0
    osqp_iters: int = 0
    qp_capped: int = 0  # QPs that ended at OSQP's iteration cap (and were accepted)
    step_inf: float = np.inf  # scaled step of the last iteration
    cost: float = np.nan
    max_defect: float = np.nan  # scaled, at the returned trajectory's linearisation point
    t_linearise_s: float = 0.0
    t_update_s: float = 0.0
    t_solve_s: float = 0.0
    t_total_s: float = 0.0
    rho_updates: int = 0  # OSQP's adaptive-rho updates (each one a KKT refactorisation)
    osqp_status: list[str] = field(default_factory=list)


class SQPSolver:
    def __init__(self, ocp: OCP):
        self.ocp = ocp
        mp = ocp.mp
        ocp.structure  # built here, on the host: the jitted linearisation closes over it
        self._D = np.tile(D_STAGE, mp.N + 1)
        self._S = ocp.structure
        self._qp = None  # set up at the first solve, with the first QP's values
        self._settings = dict(
            eps_abs=mp.osqp_eps, eps_rel=mp.osqp_eps, max_iter=mp.osqp_max_iter,
            warm_starting=True, polishing=False, verbose=False, scaling=mp.osqp_scaling,
            adaptive_rho=mp.osqp_adaptive_rho, check_termination=mp.osqp_check_termination,
            check_dualgap=mp.osqp_check_dualgap, alpha=mp.osqp_alpha, rho=mp.osqp_rho,
            # a fixed interval: OSQP's default (0) adapts rho on a fraction of the measured setup
            # TIME, which makes iterates, and so campaign results, depend on machine load
            adaptive_rho_interval=25,
        )
        self._max_iter = mp.osqp_max_iter
        self._zero = np.zeros(ocp.n_var)
        self._zero_y = np.zeros(ocp.n_con)

    def _linearise(self, Z, P, x_meas, u_meas):
        inp = np.concatenate([Z.ravel(), np.ravel(P), x_meas, u_meas])
        return split_packed(self._S, self.ocp.linearise_vector(inp))

    def solve(
        self, Z, P, x_meas, u_meas, max_iters: int, step_tol: float,
        osqp_max_iter: int | None = None,
    ):
        """Run up to ``max_iters`` SQP iterations from the guess ``Z: (N+1, 13)``.

        Returns ``(Z_new, info)``. On a failed or non-finite QP the iteration stops and the last
        good trajectory is returned with ``info.status`` saying why.
        """
        info = SQPInfo()
        t_start = time.perf_counter()
        Z = np.array(Z, dtype=float)
        for _ in range(max_iters):
            t0 = time.perf_counter()
            Px, q, Ax, l, u, cost, max_def = self._linearise(Z, P, x_meas, u_meas)
            t1 = time.perf_counter()
            if self._qp is None:
                self._qp = osqp.OSQP()
                self._qp.setup(
                    P=self.ocp.csc("P", Px), q=q, A=self.ocp.csc("A", Ax), l=l, u=u,
                    **self._settings,
                )
                self._solver = self._qp._solver
            else:  # the wrapper's update() also keeps derivative caches we never use
                self._solver.update_data_vec(q=q, l=l, u=u)
                self._solver.update_data_mat(P_x=Px, P_i=None, A_x=Ax, A_i=None)
            if osqp_max_iter is not None and osqp_max_iter != self._max_iter:
                self._qp.update_settings(max_iter=osqp_max_iter)
                self._max_iter = osqp_max_iter
            # The step of the previous QP is no guess for this one (the linearisation point
            # moved by it); its multipliers are.
            if self.ocp.mp.osqp_warm_duals:
                self._solver.warm_start(self._zero, None)
            else:
                self._solver.warm_start(self._zero, self._zero_y)
            t2 = time.perf_counter()
            self._solver.solve()
            t3 = time.perf_counter()
            res = self._solver.info
            info.t_linearise_s += t1 - t0
            info.t_update_s += t2 - t1
            info.t_solve_s += t3 - t2
            info.cost, info.max_defect = float(cost), float(max_def)
            info.osqp_iters += int(res.iter)
            info.rho_updates += int(res.rho_updates)
            info.osqp_status.append(str(res.status))
            # Accepted: solved, solved inaccurate, and an iteration-capped ADMM iterate whose
            # primal residual is small (real-time iteration: the next replan refines it).
            # Anything else (infeasible, non-convex, ...) is a failure.
            status = res.status_val
            capped = status == OSQP_MAX_ITER_REACHED
            info.qp_capped += int(capped)
            if not (status in (OSQP_SOLVED, OSQP_SOLVED_INACCURATE) or (
                capped and res.prim_res <= MAX_ACCEPTED_PRIM_RES
            )):
                info.status = STATUS_QP_FAILED
                break
            dz = self._solver.solution.x  # a fresh array (the binding copies it out)
            step_inf = float(np.max(np.abs(dz)))
            if not np.isfinite(step_inf):  # a NaN or an inf anywhere in dz
                info.status = STATUS_NONFINITE
                break
            Z = Z + (dz * self._D).reshape(Z.shape)
            info.sqp_iters += 1
            info.step_inf = step_inf
            if info.step_inf < step_tol:
                break
        info.t_total_s = time.perf_counter() - t_start
        return Z, info
