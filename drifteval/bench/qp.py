"""``drifteval bench qp``: the MPC's QPs, recorded in one closed-loop run and replayed, so that
any QP route can be measured on the same problems.

Each QP is one SQP step in the OCP's scaled units (``ocp.D_STAGE``)::

    min 0.5 z'Pz + q'z  s.t.  l <= Az <= u,    z: (n_var,) = (N+1) stages of 13, stacked

with P (upper triangle) and A on the fixed CSC patterns of :class:`~drifteval.control.mpc.ocp.OCP`.

- :func:`record_qps` runs one closed-loop MPC run, built as ``bench mpc`` builds it, and records
  every QP the :class:`~drifteval.control.mpc.sqp.SQPSolver` hands to OSQP: the values Px, Ax,
  q, l, u, the warm start, the iteration cap and what OSQP returned; the patterns and OSQP's
  settings once. It replaces the name ``osqp`` of :mod:`drifteval.control.mpc.sqp` by a
  recording shim for the run only (restored afterwards, also on error). The shim copies values
  and passes every call on unchanged, so the run's bits are those of a run without it.
- :func:`save` / :func:`load`: a compressed ``.npz`` of plain arrays (strings and JSON text
  included), which ``np.load(..., allow_pickle=False)`` reads.
- :func:`replay_osqp`: the QPs solved again in their order, as SQPSolver solves them: an OSQP
  set up with the first QP of each recorded solver, then updated (values only), warm-started and
  solved, each QP timed (median over passes, one core). The order matters: OSQP keeps its
  iterates, in its own scaling, from one QP to the next, which a QP's recorded warm start alone
  does not restore. With the run's settings the replay reproduces the recorded solutions
  bit for bit: OSQP computes without a clock (docs/design.md, "OSQP's settings").
- :func:`reference`: each QP solved alone, cold, at eps 1e-10 with polishing: the accuracy
  reference. :func:`compare`: per route, time per QP, iterations, QPs at the iteration cap, and
  the primal and cost differences to the reference.
"""

from __future__ import annotations

import json
import shlex
import time
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path
from types import SimpleNamespace
from typing import Any, Iterator

import numpy as np

from drifteval._jax import pinned_to_one_core

FORMAT = "drifteval-qp-recording"
VERSION = 1
# The accuracy reference: OSQP's tightest useful tolerance, polished, each QP alone and cold.
# Adaptive rho helps it converge; its interval is fixed so that no clock enters.
REFERENCE_SETTINGS = dict(
    eps_abs=1e-10, eps_rel=1e-10, eps_prim_inf=1e-12, eps_dual_inf=1e-12, max_iter=50_000,
    polishing=True, polish_refine_iter=10, scaling=10, adaptive_rho=True,
    adaptive_rho_interval=25, check_termination=25, warm_starting=False, verbose=False,
)
OSQP_MAX_ITER_REACHED = 7  # osqp.ext_builtin.osqp_status_type
# The OSQP settings a route may change (``--osqp KEY=VALUE``), each with its type.
ROUTE_SETTINGS = {
    "eps_abs": float, "eps_rel": float, "max_iter": int, "rho": float, "sigma": float,
    "alpha": float, "scaling": int, "adaptive_rho": bool, "adaptive_rho_interval": int,
    "check_termination": int, "polishing": bool, "warm_starting": bool,
}


def route_settings(pairs: dict[str, str]) -> dict[str, Any]:
    """``{"max_iter": "200"}`` as OSQP settings of :data:`ROUTE_SETTINGS`' types; ValueError
    naming the first key or value that is not one."""
    out: dict[str, Any] = {}
    for key, text in pairs.items():
        kind = ROUTE_SETTINGS.get(key)
        if kind is None:
            raise ValueError(f"{key} is not an OSQP setting a route may change; allowed: "
                             f"{', '.join(ROUTE_SETTINGS)}")
        try:
            if kind is bool:
                if text.lower() not in ("true", "false", "1", "0"):
                    raise ValueError
                value = text.lower() in ("true", "1")
            else:
                value = kind(text)
        except ValueError:
            raise ValueError(f"{key} must be {'true or false' if kind is bool else kind.__name__}"
                             f", got {text!r}") from None
        if kind is not bool and not value > 0:
            raise ValueError(f"{key} must be > 0, got {text!r}")
        out[key] = value
    return out
TRACE_EVERY = 5  # the recorded run's trace (its metrics use every plant step)


# -- the recording ------------------------------------------------------------------------------


@dataclass
class QPRecording:
    """The QPs of one closed-loop run, in the order OSQP solved them (``n`` QPs).

    Per QP: ``Px: (n, nnz_P)``, ``Ax: (n, nnz_A)``, ``q: (n, n_var)``, ``l``, ``u: (n, n_con)``;
    the warm start OSQP had before the solve, ``x_ws: (n, n_var)`` and ``y_ws: (n, n_con)`` (the
    iterates of the solver's previous solve as OSQP reported them, zeros after a setup, then
    whatever ``warm_start`` set; ``x_ws_set`` / ``y_ws_set`` say whether that solve's
    ``warm_start`` call gave them); ``max_iter``; OSQP's ``x``, ``y``, ``status``,
    ``status_val``, ``iters`` and ``prim_res``; ``solver``, the index of the OSQP object (one per
    SQPSolver) that solved it. Once: the CSC patterns (P's upper triangle), the settings OSQP was
    set up with, and ``meta`` (the run: scenario, speed, distance, MPC options, status, metrics).
    """

    settings: dict
    meta: dict
    P_indices: np.ndarray
    P_indptr: np.ndarray
    A_indices: np.ndarray
    A_indptr: np.ndarray
    Px: np.ndarray
    Ax: np.ndarray
    q: np.ndarray
    l: np.ndarray
    u: np.ndarray
    x_ws: np.ndarray
    y_ws: np.ndarray
    x_ws_set: np.ndarray
    y_ws_set: np.ndarray
    max_iter: np.ndarray
    x: np.ndarray
    y: np.ndarray
    status: np.ndarray
    status_val: np.ndarray
    iters: np.ndarray
    prim_res: np.ndarray
    solver: np.ndarray

    @property
    def n_qps(self) -> int:
        return int(self.q.shape[0])

    @property
    def n_var(self) -> int:
        return int(self.q.shape[1])

    @property
    def n_con(self) -> int:
        return int(self.l.shape[1])

    def P(self, i: int):
        import scipy.sparse as sp

        return sp.csc_matrix((self.Px[i], self.P_indices, self.P_indptr),
                             shape=(self.n_var, self.n_var))

    def A(self, i: int):
        import scipy.sparse as sp

        return sp.csc_matrix((self.Ax[i], self.A_indices, self.A_indptr),
                             shape=(self.n_con, self.n_var))

    def take(self, index) -> "QPRecording":
        """The QPs at ``index`` (a slice or indices) as a recording of their own. A prefix
        (``slice(0, n)``) replays as the run solved it; other QPs are QPs alone (for
        :func:`reference`), since OSQP carries its iterates from each QP to the next."""
        per_qp = {name: getattr(self, name)[index] for name in _PER_QP}
        return replace(self, **per_qp, meta={"n_qps_of_run": self.n_qps, **self.meta})


_ONCE = ("P_indices", "P_indptr", "A_indices", "A_indptr")
_PER_QP = ("Px", "Ax", "q", "l", "u", "x_ws", "y_ws", "x_ws_set", "y_ws_set", "max_iter", "x",
           "y", "status", "status_val", "iters", "prim_res", "solver")


class RecordingError(ValueError):
    """A file that is not a readable QP recording; the message names the file."""


@dataclass
class _Log:
    """What the shim collects during a run: the pattern and settings once, a row per solve."""

    once: dict = field(default_factory=dict)
    rows: list = field(default_factory=list)
    n_solvers: int = 0


class _RecordingSolver:
    """Stands in for OSQP's C solver object (``OSQP._solver``, which SQPSolver calls directly):
    every call goes on unchanged; the current values are copied, and each solve is logged."""

    def __init__(self, inner, wrapper, log: _Log, index: int, P, q, A, l, u) -> None:
        self._inner, self._wrapper, self._log, self._index = inner, wrapper, log, index
        self._Px, self._Ax = np.array(P.data, dtype=float), np.array(A.data, dtype=float)
        self._q, self._l, self._u = (np.array(v, dtype=float) for v in (q, l, u))
        self._x_ws, self._y_ws = np.zeros(len(self._q)), np.zeros(len(self._l))
        self._x_set = self._y_set = False

    def __getattr__(self, name):
        return getattr(self._inner, name)

    def update_data_vec(self, q=None, l=None, u=None):
        for name, v in (("_q", q), ("_l", l), ("_u", u)):
            if v is not None:
                setattr(self, name, np.array(v, dtype=float))
        return self._inner.update_data_vec(q=q, l=l, u=u)

    def update_data_mat(self, P_x=None, P_i=None, A_x=None, A_i=None):
        if P_i is not None or A_i is not None:  # SQPSolver never updates a part of a matrix
            raise NotImplementedError("the QP recorder takes whole-matrix updates only")
        if P_x is not None:
            self._Px = np.array(P_x, dtype=float)
        if A_x is not None:
            self._Ax = np.array(A_x, dtype=float)
        return self._inner.update_data_mat(P_x=P_x, P_i=P_i, A_x=A_x, A_i=A_i)

    def warm_start(self, x=None, y=None):
        if x is not None:
            self._x_ws, self._x_set = np.array(x, dtype=float), True
        if y is not None:
            self._y_ws, self._y_set = np.array(y, dtype=float), True
        return self._inner.warm_start(x, y)

    def solve(self):
        out = self._inner.solve()
        info, sol = self._inner.info, self._inner.solution
        x, y = np.array(sol.x, dtype=float), np.array(sol.y, dtype=float)
        self._log.rows.append(dict(
            Px=self._Px, Ax=self._Ax, q=self._q, l=self._l, u=self._u, x_ws=self._x_ws,
            y_ws=self._y_ws, x_ws_set=self._x_set, y_ws_set=self._y_set,
            max_iter=int(self._wrapper.settings.max_iter), x=x, y=y, status=str(info.status),
            status_val=int(info.status_val), iters=int(info.iter),
            prim_res=float(info.prim_res), solver=self._index,
        ))
        self._x_ws, self._y_ws = x, y  # OSQP goes on from its last iterates
        self._x_set = self._y_set = False
        return out


def _recording_osqp(log: _Log):
    """An ``osqp`` module stand-in whose ``OSQP`` records into ``log``."""
    import osqp

    class RecordingOSQP(osqp.OSQP):
        def setup(self, P, q, A, l, u, **settings):
            super().setup(P=P, q=q, A=A, l=l, u=u, **settings)
            pattern = {"P_indices": P.indices, "P_indptr": P.indptr, "A_indices": A.indices,
                       "A_indptr": A.indptr}
            if not log.once:
                log.once = {"settings": dict(settings),
                            **{k: np.array(v, dtype=np.int64) for k, v in pattern.items()}}
            elif settings != log.once["settings"] or any(
                    not np.array_equal(v, log.once[k]) for k, v in pattern.items()):
                raise RuntimeError("the QP recorder found two OSQP setups with other patterns "
                                   "or settings in one run")
            self._solver = _RecordingSolver(self._solver, self, log, log.n_solvers, P, q, A, l, u)
            log.n_solvers += 1

    return SimpleNamespace(OSQP=RecordingOSQP)


@contextmanager
def _recording() -> Iterator[_Log]:
    """For the duration of the block, every OSQP that SQPSolver sets up records its solves."""
    from drifteval.control.mpc import sqp

    log = _Log()
    original = sqp.osqp
    sqp.osqp = _recording_osqp(log)
    try:
        yield log
    finally:
        sqp.osqp = original


def build_run(scenario: str = "s2", speed_mps: float | None = 25.0,
              distance_m: float | None = None, **mpc_options):
    """``(Scenario, MPCController)`` of a recorded run, as ``bench mpc`` builds them: the paper's
    scenario (S2 with its ice patches) at ``speed_mps`` (None: the paper's speed) over
    ``distance_m`` (None: the scenario's); ``mpc_options`` are :class:`MPCParams` fields.
    A bad value raises :class:`~drifteval.scenario.scenarios.ScenarioError` naming its field."""
    from drifteval.control.mpc import MPCController, MPCParams
    from drifteval.scenario.scenarios import make_scenario

    sc = make_scenario(scenario, speed_mps)
    if distance_m is not None:
        sc = sc.replace(distance_m=float(distance_m))
    return sc, MPCController(MPCParams(**mpc_options), sc.vehicle)


def record_qps(scenario: str = "s2", speed_mps: float | None = 25.0,
               distance_m: float | None = None, **mpc_options) -> QPRecording:
    """Run one closed loop (:func:`build_run`) and record every QP OSQP solved in it."""
    import osqp

    from drifteval.sim.closed_loop import run

    sc, ctl = build_run(scenario, speed_mps, distance_m, **mpc_options)
    t0 = time.perf_counter()
    with _recording() as log:
        out = run(sc, ctl, trace_every=TRACE_EVERY)
    wall = time.perf_counter() - t0
    if not log.rows:
        raise RuntimeError(f"the run ({out.status}) solved no QP")
    meta = {
        "scenario": scenario, "v_ref_mps": sc.v_ref_mps, "distance_m": sc.distance_m,
        "mpc_options": mpc_options, "run_status": out.status,
        "metrics": {k: v.item() if isinstance(v, np.generic) else v
                    for k, v in out.metrics.items()},
        "record_wall_s": wall, "n_solvers": log.n_solvers, "osqp_version": osqp.__version__,
    }
    per_qp = {k: np.array([r[k] for r in log.rows]) for k in _PER_QP}
    return QPRecording(settings=log.once["settings"], meta=meta,
                       **{k: log.once[k] for k in _ONCE}, **per_qp)


def save(rec: QPRecording, path: str | Path) -> Path:
    """Write ``rec`` to ``path`` (a compressed ``.npz`` of plain arrays), atomically."""
    from drifteval._io import atomic_write

    arrays = {k: getattr(rec, k) for k in (*_ONCE, *_PER_QP)}
    arrays["status"] = np.asarray(rec.status, dtype=str)
    text = {"format": FORMAT, "settings": json.dumps(rec.settings), "meta": json.dumps(rec.meta)}
    return atomic_write(path, lambda f: np.savez_compressed(
        f, version=np.int64(VERSION), **{k: np.array(v) for k, v in text.items()}, **arrays))


def load(path: str | Path) -> QPRecording:
    """The recording :func:`save` wrote to ``path``; :class:`RecordingError` for a file that is
    missing or is not one."""
    path = Path(path)
    if not path.is_file():
        raise RecordingError(f"{path}: no such file" if not path.exists() else
                             f"{path}: not a file")
    try:
        with open(path, "rb") as f:
            magic = f.read(4)
    except OSError as err:
        raise RecordingError(f"{path}: cannot be read ({err.strerror or err})") from None
    if magic != b"PK\x03\x04":  # every .npz is a zip file
        raise RecordingError(f"{path}: not a QP recording (not an .npz file)")
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except Exception as err:  # noqa: BLE001 - whatever numpy or zipfile says: a damaged npz
        raise RecordingError(f"{path}: not a QP recording (not a readable .npz: "
                             f"{' '.join(str(err).split())[:120]})") from None
    missing = [k for k in ("format", "version", "settings", "meta", *_ONCE, *_PER_QP)
               if k not in data]
    if missing or str(data["format"]) != FORMAT:
        raise RecordingError(f"{path}: not a QP recording (no {FORMAT} arrays"
                             + (f"; missing {', '.join(missing[:4])})" if missing else ")"))
    if int(data["version"]) != VERSION:
        raise RecordingError(f"{path}: a QP recording of version {int(data['version'])}; this "
                             f"drifteval reads version {VERSION}")
    try:
        rec = QPRecording(settings=json.loads(str(data["settings"])),
                          meta=json.loads(str(data["meta"])),
                          **{k: data[k] for k in (*_ONCE, *_PER_QP)})
    except ValueError as err:
        raise RecordingError(f"{path}: a damaged QP recording ({err})") from None
    _check_shapes(rec, path)
    return rec


def _check_shapes(rec: QPRecording, path: Path) -> None:
    n, n_var, n_con = rec.q.shape[0], rec.q.shape[-1], rec.l.shape[-1]
    want = {"Px": (n, len(rec.P_indices)), "Ax": (n, len(rec.A_indices)), "q": (n, n_var),
            "l": (n, n_con), "u": (n, n_con), "x_ws": (n, n_var), "y_ws": (n, n_con),
            "x": (n, n_var), "y": (n, n_con), "P_indptr": (n_var + 1,), "A_indptr": (n_var + 1,),
            **{k: (n,) for k in ("x_ws_set", "y_ws_set", "max_iter", "status", "status_val",
                                 "iters", "prim_res", "solver")}}
    bad = [k for k, shape in want.items() if getattr(rec, k).shape != shape]
    if bad or n == 0 or rec.q.ndim != 2:
        raise RecordingError(f"{path}: a damaged QP recording (arrays of inconsistent shapes: "
                             f"{', '.join(bad) or 'no QPs'})")


# -- replays and the reference ------------------------------------------------------------------


def _solve_pass(rec: QPRecording, settings: dict, max_iter: np.ndarray) -> dict:
    """One pass over the recorded QPs, each as SQPSolver solves it, timed."""
    import osqp

    n = rec.n_qps
    out = {"times_ms": np.zeros(n), "iters": np.zeros(n, dtype=np.int64),
           "status_val": np.zeros(n, dtype=np.int64), "status": [""] * n,
           "x": np.zeros((n, rec.n_var)), "y": np.zeros((n, rec.n_con))}
    qp = solver = None
    cap = None
    for i in range(n):
        fresh = i == 0 or rec.solver[i] != rec.solver[i - 1]
        x_ws = rec.x_ws[i] if rec.x_ws_set[i] else None
        y_ws = rec.y_ws[i] if rec.y_ws_set[i] else None
        t0 = time.perf_counter_ns()
        if fresh:
            qp = osqp.OSQP()
            qp.setup(P=rec.P(i), q=rec.q[i], A=rec.A(i), l=rec.l[i], u=rec.u[i], **settings)
            solver, cap = qp._solver, settings["max_iter"]
        else:  # what SQPSolver calls: values only, no derivative caches
            solver.update_data_vec(q=rec.q[i], l=rec.l[i], u=rec.u[i])
            solver.update_data_mat(P_x=rec.Px[i], P_i=None, A_x=rec.Ax[i], A_i=None)
        if max_iter[i] != cap:
            qp.update_settings(max_iter=int(max_iter[i]))
            cap = max_iter[i]
        if x_ws is not None or y_ws is not None:
            solver.warm_start(x_ws, y_ws)
        solver.solve()
        x = solver.solution.x
        out["times_ms"][i] = 1e-6 * (time.perf_counter_ns() - t0)
        info = solver.info
        out["x"][i], out["y"][i] = x, solver.solution.y
        out["iters"][i], out["status_val"][i] = info.iter, info.status_val
        out["status"][i] = str(info.status)
    return out


def replay_osqp(rec: QPRecording, settings: dict | None = None, reps: int = 3) -> dict:
    """Solve the recorded QPs again with OSQP, in order, as SQPSolver does (module docstring).

    ``settings``: OSQP settings that replace the run's (None: the run's own); a ``max_iter``
    among them caps every QP, where the run's cap is each QP's recorded one (ten times higher at
    a cold start). Each QP's time is the update (or, for a solver's first QP, the setup), the
    warm start, the solve and reading ``x``: the median over ``reps`` passes, every thread on one
    core. Returns the times ``times_ms: (n,)``, ``iters``, ``status``, ``status_val``, ``x``,
    ``y`` and the caps ``max_iter`` (of the first pass; ``same_every_pass`` says whether the
    other passes gave the same bits)."""
    if reps < 1:
        raise ValueError(f"reps must be >= 1, got {reps}")
    merged = {**rec.settings, **(settings or {})}
    max_iter = (np.full(rec.n_qps, int(settings["max_iter"])) if settings and "max_iter" in
                settings else np.asarray(rec.max_iter))
    passes = []
    with pinned_to_one_core():
        for _ in range(reps):
            passes.append(_solve_pass(rec, merged, max_iter))
    first = passes[0]
    same = all(np.array_equal(p["x"], first["x"]) and np.array_equal(p["iters"], first["iters"])
               for p in passes[1:])
    return {**first, "times_ms": np.median([p["times_ms"] for p in passes], axis=0),
            "max_iter": max_iter, "settings": merged, "reps": reps, "same_every_pass": same}


def reference(rec: QPRecording) -> dict:
    """Each QP solved alone by a fresh OSQP at :data:`REFERENCE_SETTINGS` (eps 1e-10, polishing):
    ``x``, ``y``, ``status``, ``status_val``, ``polish`` (OSQP's polish status: 1 polished),
    ``iters``, ``cost`` and ``violation`` (the largest violation of l <= Az <= u)."""
    import osqp

    n = rec.n_qps
    out = {"x": np.zeros((n, rec.n_var)), "y": np.zeros((n, rec.n_con)), "status": [""] * n,
           "status_val": np.zeros(n, dtype=np.int64), "polish": np.zeros(n, dtype=np.int64),
           "iters": np.zeros(n, dtype=np.int64)}
    t0 = time.perf_counter()
    for i in range(n):
        qp = osqp.OSQP()
        qp.setup(P=rec.P(i), q=rec.q[i], A=rec.A(i), l=rec.l[i], u=rec.u[i],
                 **REFERENCE_SETTINGS)
        qp._solver.solve()
        info, sol = qp._solver.info, qp._solver.solution
        out["x"][i], out["y"][i] = sol.x, sol.y
        out["status"][i], out["status_val"][i] = str(info.status), info.status_val
        out["polish"][i], out["iters"][i] = info.status_polish, info.iter
    out["wall_s"] = time.perf_counter() - t0
    out["cost"] = qp_cost(rec, out["x"])
    out["violation"] = qp_violation(rec, out["x"])
    out["max_iter"] = np.full(n, REFERENCE_SETTINGS["max_iter"])
    out["settings"] = dict(REFERENCE_SETTINGS)
    return out


def qp_cost(rec: QPRecording, X: np.ndarray) -> np.ndarray:
    """``0.5 z'Pz + q'z`` of each QP at its row of ``X: (n, n_var)`` (P from its upper
    triangle)."""
    rows = rec.P_indices
    cols = np.repeat(np.arange(rec.n_var), np.diff(rec.P_indptr))
    weight = np.where(rows == cols, 0.5, 1.0)  # off the diagonal: both triangles
    quad = np.sum(rec.Px * weight * X[:, rows] * X[:, cols], axis=1)
    return quad + np.sum(rec.q * X, axis=1)


def qp_activity(rec: QPRecording, X: np.ndarray) -> np.ndarray:
    """``Az: (n, n_con)`` of each QP at its row of ``X``."""
    import scipy.sparse as sp

    nnz = len(rec.A_indices)
    cols = np.repeat(np.arange(rec.n_var), np.diff(rec.A_indptr))
    to_rows = sp.csr_matrix((np.ones(nnz), (np.arange(nnz), rec.A_indices)),
                            shape=(nnz, rec.n_con))
    return np.asarray((rec.Ax * X[:, cols]) @ to_rows)


def qp_violation(rec: QPRecording, X: np.ndarray) -> np.ndarray:
    """Each QP's largest violation of ``l <= Az <= u`` at its row of ``X``."""
    Az = qp_activity(rec, X)
    return np.max(np.maximum(np.maximum(rec.l - Az, Az - rec.u), 0.0), axis=1)


def _pct(a, p) -> float:
    return float(np.percentile(np.asarray(a, dtype=float), p))


def _counts(values) -> dict[str, int]:
    names, counts = np.unique(np.asarray(values, dtype=str), return_counts=True)
    return {str(k): int(c) for k, c in zip(names, counts)}


def compare(rec: QPRecording, ref: dict, routes: dict[str, dict]) -> dict[str, dict]:
    """Each route (a :func:`replay_osqp`-like dict: ``x``, ``times_ms``, ``iters``, ``status``,
    ``max_iter``) against the reference: ms per QP (median, p90, p99, max, mean), iterations
    (median, max), QPs at the iteration cap, OSQP's statuses, per QP the largest ``|z - z_ref|``
    in the QP's scaled units (median and max over the QPs), the largest relative cost difference
    ``|f - f_ref| / max(|f_ref|, 1)`` and the largest constraint violation."""
    out = {}
    for name, r in routes.items():
        X = np.asarray(r["x"])
        dz = np.max(np.abs(X - ref["x"]), axis=1)
        cost = qp_cost(rec, X)
        rel = np.abs(cost - ref["cost"]) / np.maximum(np.abs(ref["cost"]), 1.0)
        t = np.asarray(r["times_ms"])
        out[name] = {
            "time_ms": {"median": _pct(t, 50), "p90": _pct(t, 90), "p99": _pct(t, 99),
                        "max": float(t.max()), "mean": float(t.mean())},
            "iters": {"median": _pct(r["iters"], 50), "max": int(np.max(r["iters"]))},
            "at_iter_cap": int(np.sum(np.asarray(r["iters"]) >= np.asarray(r["max_iter"]))),
            "status": _counts(r["status"]),
            "max_abs_dz": {"median": float(np.median(dz)), "max": float(dz.max())},
            "max_rel_cost_diff": float(rel.max()),
            "max_violation": float(qp_violation(rec, X).max()),
        }
    return out


# -- the benchmark ------------------------------------------------------------------------------


def command_line(scenario: str | None = None, speed_mps: float | None = None,
                 distance_m: float | None = None, reps: int = 3, record_path=None,
                 from_path=None, osqp_settings: dict | None = None) -> str:
    """The ``drifteval bench qp`` command that measures what these arguments do."""
    args = ["drifteval", "bench", "qp"]
    if from_path is not None:
        args += ["--from", str(from_path)]
    else:
        args += ["--scenario", scenario or "s2"]
        if speed_mps is not None:
            args += ["--speed", f"{speed_mps:g}"]
        if distance_m is not None:
            args += ["--distance", f"{distance_m:g}"]
    if record_path is not None:
        args += ["--record", str(record_path)]
    for key, value in (osqp_settings or {}).items():
        args += ["--osqp", f"{key}={value}"]
    return shlex.join([*args, "--reps", str(reps)])


def run_qp_bench(scenario: str = "s2", speed_mps: float | None = 25.0,
                 distance_m: float | None = None, reps: int = 3,
                 record_path: str | Path | None = None, from_path: str | Path | None = None,
                 recording: QPRecording | None = None,
                 osqp_settings: dict | None = None) -> dict:
    """Record the QPs of one run (or read them: ``from_path``, or a ``recording`` already read
    from it), save them to ``record_path`` if given, replay them with the run's OSQP settings
    (and, with ``osqp_settings``, once more with those replacing the run's: the route
    ``osqp with KEY=VALUE, ...``) and compare each replay with the reference.

    The keys (``--json``): ``command`` (the command line), ``source`` ("run" or the file read),
    ``saved_to`` (with ``record_path``), ``scenario``, ``v_ref_mps``, ``distance_m``,
    ``run_status``, ``record_wall_s``, ``n_qps``, ``n_solvers``, ``osqp_settings``, ``reps``,
    ``recorded`` (OSQP's statuses, iterations and caps in the run), ``replay_matches_recording``
    (``x_identical``, ``max_abs_dx``, ``iters_identical``, ``same_every_pass``), ``reference``
    (``settings``, ``status``, ``polished``, ``iters``, ``max_violation``, ``wall_s``) and
    ``routes``: route name -> :func:`compare`'s figures and the route's ``settings``."""
    d: dict[str, Any] = {"command": command_line(scenario, speed_mps, distance_m, reps,
                                                 record_path, from_path, osqp_settings)}
    if recording is None:
        recording = load(from_path) if from_path is not None else record_qps(
            scenario, speed_mps, distance_m)
    rec = recording
    if record_path is not None:
        save(rec, record_path)
        d["saved_to"] = str(record_path)
    m = rec.meta
    d.update({
        "source": "run" if from_path is None else str(from_path),
        "scenario": m["scenario"], "v_ref_mps": m["v_ref_mps"], "distance_m": m["distance_m"],
        "run_status": m["run_status"], "record_wall_s": m["record_wall_s"],
        "n_qps": rec.n_qps, "n_solvers": int(len(np.unique(rec.solver))),
        "osqp_settings": rec.settings, "reps": reps,
        "recorded": {"status": _counts(rec.status),
                     "iters": {"median": _pct(rec.iters, 50), "max": int(rec.iters.max())},
                     "max_iter": _counts(rec.max_iter)},
    })
    replay = replay_osqp(rec, reps=reps)
    d["replay_matches_recording"] = {
        "x_identical": bool(np.array_equal(replay["x"], rec.x)),
        "max_abs_dx": float(np.max(np.abs(replay["x"] - rec.x))),
        "iters_identical": bool(np.array_equal(replay["iters"], rec.iters)),
        "same_every_pass": replay["same_every_pass"],
    }
    ref = reference(rec)
    d["reference"] = {
        "settings": ref["settings"], "status": _counts(ref["status"]),
        "polished": int(np.sum(ref["polish"] == 1)),
        "iters": {"median": _pct(ref["iters"], 50), "max": int(ref["iters"].max())},
        "max_violation": float(ref["violation"].max()), "wall_s": ref["wall_s"],
    }
    routes = {"osqp": replay}
    if osqp_settings:
        name = "osqp with " + ", ".join(f"{k}={v}" for k, v in osqp_settings.items())
        routes[name] = replay_osqp(rec, settings=osqp_settings, reps=reps)
    d["routes"] = compare(rec, ref, routes)
    d["routes"]["osqp"]["settings"] = "the run's"
    if osqp_settings:
        d["routes"][name]["settings"] = dict(osqp_settings)
    return d


def format_qp_bench(d: dict) -> str:
    rs = d["reference"]["settings"]
    s = d["osqp_settings"]
    caps = ", ".join(f"{k} ({v} QPs)" for k, v in d["recorded"]["max_iter"].items())
    match = d["replay_matches_recording"]
    lines = [
        d["command"],
        f"QPs of the MPC's SQP, {d['scenario'].upper()} at {d['v_ref_mps']:g} m/s over "
        f"{d['distance_m']:g} m (run {d['run_status']}): {d['n_qps']} QPs of {d['n_solvers']} "
        f"OSQP solver{'s' if d['n_solvers'] != 1 else ''}"
        + (f", from {d['source']}" if d["source"] != "run" else
           f", recorded in a run of {d['record_wall_s']:.1f} s wall")
        + (f", saved to {d['saved_to']}" if "saved_to" in d else ""),
        f"  the run's OSQP: eps {s['eps_abs']:g}, rho {s['rho']:g}, alpha {s['alpha']:g}, "
        f"scaling {s['scaling']}, adaptive rho {s['adaptive_rho']}, check every "
        f"{s['check_termination']}; max_iter {caps}",
        "  recorded: " + ", ".join(f"{k} {v}" for k, v in d["recorded"]["status"].items())
        + f"; iterations median {d['recorded']['iters']['median']:.0f} max "
        f"{d['recorded']['iters']['max']}",
        "  replay with the run's settings: solutions "
        + ("identical to the recording" if match["x_identical"] else
           f"differ from the recording by up to {match['max_abs_dx']:.1e}")
        + (", iterations identical" if match["iters_identical"] else ", iterations differ")
        + ("" if match["same_every_pass"] else "; passes differ"),
        f"  reference (OSQP eps {rs['eps_abs']:g}, polishing, max_iter {rs['max_iter']}, each QP "
        "alone): " + ", ".join(f"{k} {v}" for k, v in d["reference"]["status"].items())
        + f"; {d['reference']['polished']} polished; max violation "
        f"{d['reference']['max_violation']:.1e}; {d['reference']['wall_s']:.1f} s",
        f"  per QP, median of {d['reps']} passes, one core (ms; dz in the QP's scaled units):",
    ]
    for name, r in d["routes"].items():
        t, it = r["time_ms"], r["iters"]
        lines.append(
            f"    {name} ({_settings_text(r['settings'])}): ms median {t['median']:.3f} p90 "
            f"{t['p90']:.3f} p99 {t['p99']:.3f} max {t['max']:.3f} mean {t['mean']:.3f}; iters "
            f"median {it['median']:.0f} max {it['max']}, {r['at_iter_cap']} at the cap")
        lines.append(
            f"      vs reference: max |dz| median {r['max_abs_dz']['median']:.1e} max "
            f"{r['max_abs_dz']['max']:.1e}; max rel cost diff {r['max_rel_cost_diff']:.1e}; "
            f"max violation {r['max_violation']:.1e}")
    return "\n".join(lines)


def _settings_text(settings) -> str:
    if isinstance(settings, str):
        return f"{settings} settings"
    return "the run's settings but " + ", ".join(f"{k}={v}" for k, v in settings.items())


def main(argv: list[str] | None = None) -> None:
    import sys

    argv = sys.argv[1:] if argv is None else argv
    d = run_qp_bench()
    print(json.dumps(d, indent=2) if "--json" in argv else format_qp_bench(d))


if __name__ == "__main__":
    main()
