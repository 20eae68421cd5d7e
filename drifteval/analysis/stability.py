"""Local stability and steering authority along a stored run (paper Sec. VI-A).

At every row of a trace (:func:`drifteval.sim.closed_loop.read_trace`) the single-track model of
eq. (1) (:func:`drifteval.vehicle.single_track.derivative`) is linearised around the logged state
and input, ``xdot ~ A x + B u`` with ``A = df/dx: (9, 9)``, ``B = df/du: (9, 4)`` from
``jax.jacfwd``, vmapped over all rows and jitted. The friction in the model is the friction
actually under each axle at that instant (front = mean of ``mu_fl, mu_fr``, rear = mean of
``mu_rl, mu_rr``), and the curvature is the road's at ``s``. This is the OPEN-loop vehicle at the
closed-loop operating point, which is what the paper's eigenvalue plot shows.

The single-track state ``[r, beta, V, dFz, omega_f, omega_r, s, dphi, e]`` is read from the
trace: ``r_radps, beta_rad, V_mps, dFz_x_N``, axle means of the wheel speeds, ``s_m, dphi_rad,
e_m``; the input ``[delta, tau_eng, tau_brake_f, tau_brake_r]`` from ``delta_rad, tau_eng_Nm``
and the sums of each axle's two brake torques (the plant splits an axle's torque evenly).

Which eigenvalues count. The path states carry no stability information: ``s`` is a pure
integrator (an exact zero eigenvalue), and ``(dphi, e)`` are kinematic integrators of the
heading and lateral offset (eigenvalues at or next to zero, ``~ +-kappa V``), whose "stability"
is entirely the controller's job. So ``max_real_eig_1ps`` is the largest real part over the
vehicle dynamics ``[r, beta, V, dFz, omega_f, omega_r]`` (the upper-left 6 x 6 block of A;
positive = locally unstable). For reference the table also keeps the value over the full 9 x 9
A (``max_real_eig_full_1ps``, never much below 0 because of the path integrators) and over the
yaw-sideslip block ``[r, beta]`` alone (``max_real_eig_yaw_slip_1ps``, the textbook bicycle
model at frozen speed and wheel speeds). Steering authority is ``d rdot / d delta`` (1/s^2) and
``d betadot / d delta`` (1/s), the B entries of the lateral states.

Columns of :func:`stability_table`: ``t_s, s_m, V_mps, beta_deg, r_radps, delta_rad,
mu_front, mu_rear, kappa_1pm, max_real_eig_1ps, max_real_eig_full_1ps,
max_real_eig_yaw_slip_1ps, drdot_ddelta_1ps2, dbetadot_ddelta_1ps, unstable``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd

from drifteval._jax import jax, jnp
from drifteval.vehicle import single_track as st
from drifteval.vehicle.params import VehicleParams

if TYPE_CHECKING:
    from drifteval.scenario.scenarios import Scenario

VEHICLE_STATES = (st.IR, st.IBETA, st.IV, st.IDFZ, st.IWF, st.IWR)
YAW_SLIP_STATES = (st.IR, st.IBETA)
# Where the rear-axle ice patch of S2 acts and the drift it provokes plays out (paper Sec. VI-A,
# "between s = 415-500 m"; to 520 m so a recovery that ends late is still counted).
S2_REAR_WINDOW_M = (415.0, 520.0)
SIMILAR = "similar"  # authority_spans' label where the runs are within tie_rel of each other
REQUIRED_COLUMNS = (
    "t_s", "s_m", "e_m", "beta_rad", "V_mps", "dphi_rad", "r_radps", "dFz_x_N",
    "omega_fl_radps", "omega_fr_radps", "omega_rl_radps", "omega_rr_radps",
    "delta_rad", "tau_eng_Nm", "tau_brake_fl_Nm", "tau_brake_fr_Nm", "tau_brake_rl_Nm",
    "tau_brake_rr_Nm", "mu_fl", "mu_fr", "mu_rl", "mu_rr",
)


def single_track_arrays(trace: pd.DataFrame, scenario: Scenario):
    """Operating points of a trace: ``X: (N, 9), U: (N, 4)``, curvature, front and rear
    friction, each ``(N,)``. Raises ``ValueError`` naming missing columns."""
    missing = [c for c in REQUIRED_COLUMNS if c not in trace.columns]
    if missing:
        raise ValueError(f"trace lacks the columns {', '.join(missing)}")
    col = lambda name: trace[name].to_numpy(dtype=float)  # noqa: E731
    X = np.column_stack([
        col("r_radps"), col("beta_rad"), col("V_mps"), col("dFz_x_N"),
        0.5 * (col("omega_fl_radps") + col("omega_fr_radps")),
        0.5 * (col("omega_rl_radps") + col("omega_rr_radps")),
        col("s_m"), col("dphi_rad"), col("e_m"),
    ])
    U = np.column_stack([
        col("delta_rad"), col("tau_eng_Nm"),
        col("tau_brake_fl_Nm") + col("tau_brake_fr_Nm"),
        col("tau_brake_rl_Nm") + col("tau_brake_rr_Nm"),
    ])
    kappa = np.asarray(scenario.road.kappa(col("s_m")), dtype=float)
    mu_f = 0.5 * (col("mu_fl") + col("mu_fr"))
    mu_r = 0.5 * (col("mu_rl") + col("mu_rr"))
    return X, U, kappa, mu_f, mu_r


@jax.jit
def _jacobians(p: VehicleParams, X, U, kappa, mu_f, mu_r):
    jac = jax.jacfwd(st.derivative, argnums=(1, 2))
    return jax.vmap(jac, in_axes=(None, 0, 0, 0, 0, 0))(p, X, U, kappa, mu_f, mu_r)


def linearise(p: VehicleParams, X, U, kappa, mu_f, mu_r) -> tuple[np.ndarray, np.ndarray]:
    """``A: (N, 9, 9)`` and ``B: (N, 9, 4)`` of eq. (1) at each operating point (rows of
    ``X: (N, 9)``, ``U: (N, 4)`` with ``kappa, mu_f, mu_r: (N,)``)."""
    A, B = _jacobians(p, jnp.asarray(X, float), jnp.asarray(U, float),
                      jnp.asarray(kappa, float), jnp.asarray(mu_f, float),
                      jnp.asarray(mu_r, float))
    return np.asarray(A), np.asarray(B)


def max_real_eig(A: np.ndarray, states: tuple[int, ...] | None = None) -> np.ndarray:
    """Largest real part of the eigenvalues of ``A: (N, n, n)`` (or of its ``states`` block),
    ``(N,)``."""
    if states is not None:
        idx = np.asarray(states)
        A = A[:, idx[:, None], idx[None, :]]
    return np.max(np.linalg.eigvals(A).real, axis=-1)


def stability_table(trace: pd.DataFrame, scenario: Scenario,
                    params: VehicleParams | None = None) -> pd.DataFrame:
    """One row per trace row: the local-stability and steering-authority metrics (module
    docstring), for the car of the run (``scenario.vehicle``, as stored in the trace; ``params``
    overrides it, e.g. to ask how another car would have fared in the same states)."""
    params = scenario.vehicle if params is None else params
    X, U, kappa, mu_f, mu_r = single_track_arrays(trace, scenario)
    A, B = linearise(params, X, U, kappa, mu_f, mu_r)
    lam = max_real_eig(A, VEHICLE_STATES)
    return pd.DataFrame({
        "t_s": trace["t_s"].to_numpy(dtype=float),
        "s_m": X[:, st.IS],
        "V_mps": X[:, st.IV],
        "beta_deg": np.degrees(X[:, st.IBETA]),
        "r_radps": X[:, st.IR],
        "delta_rad": U[:, 0],
        "mu_front": mu_f,
        "mu_rear": mu_r,
        "kappa_1pm": kappa,
        "max_real_eig_1ps": lam,
        "max_real_eig_full_1ps": max_real_eig(A),
        "max_real_eig_yaw_slip_1ps": max_real_eig(A, YAW_SLIP_STATES),
        "drdot_ddelta_1ps2": B[:, st.IR, 0],
        "dbetadot_ddelta_1ps": B[:, st.IBETA, 0],
        "unstable": lam > 0.0,
    })


# -- summaries -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Span:
    """A stretch of a run: from ``s_start_m`` to ``s_end_m``, ``t_start_s`` to ``t_end_s``."""

    s_start_m: float
    s_end_m: float
    t_start_s: float
    t_end_s: float

    @property
    def distance_m(self) -> float:
        return self.s_end_m - self.s_start_m

    @property
    def duration_s(self) -> float:
        return self.t_end_s - self.t_start_s


def spans(t: np.ndarray, s: np.ndarray, mask: np.ndarray) -> list[Span]:
    """The runs of True in ``mask`` (all ``(N,)``), each sample held until the next one (the
    last sample of the series has zero width)."""
    t, s, mask = np.asarray(t, float), np.asarray(s, float), np.asarray(mask, bool)
    edges = np.flatnonzero(np.diff(np.concatenate([[0], mask.astype(int), [0]])))
    out = []
    for a, b in zip(edges[::2], edges[1::2]):
        stop = min(b, len(t) - 1)
        out.append(Span(float(s[a]), float(s[stop]), float(t[a]), float(t[stop])))
    return out


def window(table: pd.DataFrame, s_window: tuple[float, float]) -> pd.DataFrame:
    lo, hi = s_window
    return table[(table["s_m"] >= lo) & (table["s_m"] <= hi)].reset_index(drop=True)


def unstable_spans(table: pd.DataFrame, s_window: tuple[float, float] = S2_REAR_WINDOW_M,
                   column: str = "max_real_eig_1ps") -> list[Span]:
    """Where, inside ``s_window``, ``column`` of a :func:`stability_table` is positive."""
    w = window(table, s_window)
    return spans(w["t_s"], w["s_m"], w[column].to_numpy() > 0.0)


def authority_spans(tables: dict[str, pd.DataFrame], s_window=S2_REAR_WINDOW_M,
                    column: str = "drdot_ddelta_1ps2", step_m: float = 0.5,
                    min_length_m: float = 2.0,
                    tie_rel: float = 0.05) -> list[tuple[str, float, float]]:
    """Which run has the larger ``|column|`` where: ``[(label, s_start_m, s_end_m), ...]`` over
    a common ``s`` grid (``step_m``) in ``s_window``; label ``"similar"`` where the two largest
    are within ``tie_rel`` of each other. Stretches shorter than ``min_length_m`` are merged
    into their neighbours so sample noise does not fragment the answer."""
    labels = list(tables) + [SIMILAR]
    # only where every run has samples (no extrapolation)
    lo = max([s_window[0]] + [float(t["s_m"].min()) for t in tables.values()])
    hi = min([s_window[1]] + [float(t["s_m"].max()) for t in tables.values()])
    if hi <= lo:
        return []
    grid = np.arange(lo, hi + 0.5 * step_m, step_m)
    values = np.vstack([np.interp(grid, t["s_m"], np.abs(t[column])) for t in tables.values()])
    best = np.argmax(values, axis=0)
    if len(tables) > 1:
        ordered = np.sort(values, axis=0)
        best[ordered[-1] - ordered[-2] <= tie_rel * ordered[-1]] = len(tables)
    runs: list[list] = []  # [index, start, end]
    for i, g in zip(best, grid):
        if runs and runs[-1][0] == i:
            runs[-1][2] = g
        else:
            runs.append([int(i), float(g), float(g)])
    for k in range(len(runs) - 1):  # contiguous: a run ends where the next starts
        runs[k][2] = runs[k + 1][1]
    merged: list[list] = []
    for run in runs:
        if merged and (run[2] - run[1] < min_length_m or merged[-1][0] == run[0]):
            merged[-1][2] = run[2]
        else:
            merged.append(run)
    if len(merged) > 1 and merged[0][2] - merged[0][1] < min_length_m:
        merged[1][1] = merged[0][1]
        merged.pop(0)
    return [(labels[i], a, b) for i, a, b in merged]


def summarise(tables: dict[str, pd.DataFrame], s_window=S2_REAR_WINDOW_M) -> dict:
    """Per run: unstable spans, total unstable time and distance, peak eigenvalue and mean
    |authority| in ``s_window``; across runs: who has the larger |d rdot/d delta| and
    |d betadot/d delta| where. JSON-friendly."""
    out: dict = {"s_window_m": list(s_window), "runs": {}}
    for label, table in tables.items():
        w = window(table, s_window)
        sp = unstable_spans(table, s_window)
        out["runs"][label] = {
            "unstable_s": sum(x.duration_s for x in sp),
            "unstable_m": sum(x.distance_m for x in sp),
            "unstable_spans": [{"s_start_m": x.s_start_m, "s_end_m": x.s_end_m,
                                "duration_s": x.duration_s, "distance_m": x.distance_m}
                               for x in sp],
            "max_real_eig_1ps": _number(w["max_real_eig_1ps"].max()),
            "mean_abs_drdot_ddelta_1ps2": _number(w["drdot_ddelta_1ps2"].abs().mean()),
            "mean_abs_dbetadot_ddelta_1ps": _number(w["dbetadot_ddelta_1ps"].abs().mean()),
            "window_time_s": float(w["t_s"].iloc[-1] - w["t_s"].iloc[0]) if len(w) else 0.0,
        }
    if len(tables) > 1:
        for key, column in (("larger_abs_drdot_ddelta", "drdot_ddelta_1ps2"),
                            ("larger_abs_dbetadot_ddelta", "dbetadot_ddelta_1ps")):
            out[key] = [{"label": label, "s_start_m": a, "s_end_m": b}
                        for label, a, b in authority_spans(tables, s_window, column)]
    return out


def _number(x) -> float | None:
    """A float, or None where there is nothing to summarise (JSON has no NaN)."""
    x = float(x)
    return x if np.isfinite(x) else None


def format_summary(summary: dict) -> str:
    """Plain-text rendering of :func:`summarise`."""
    lo, hi = summary["s_window_m"]
    lines = [f"local stability in s = {lo:g}-{hi:g} m (largest Re(eig) of A over "
             f"[r, beta, V, dFz, omega_f, omega_r] > 0 = locally unstable)"]
    for label, d in summary["runs"].items():
        if d["max_real_eig_1ps"] is None:
            lines.append(f"  {label}: no samples in this stretch")
            continue
        lines.append(f"  {label}: unstable {d['unstable_s']:.2f} s / {d['unstable_m']:.1f} m "
                     f"of {d['window_time_s']:.2f} s in {len(d['unstable_spans'])} stretch(es); "
                     f"peak Re(eig) {d['max_real_eig_1ps']:+.2f} 1/s; mean |d rdot/d delta| "
                     f"{d['mean_abs_drdot_ddelta_1ps2']:.2f} 1/s^2, mean |d betadot/d delta| "
                     f"{d['mean_abs_dbetadot_ddelta_1ps']:.3f} 1/s")
        for x in d["unstable_spans"]:
            lines.append(f"      s = {x['s_start_m']:.1f}-{x['s_end_m']:.1f} m "
                         f"({x['duration_s']:.2f} s)")
    for key, name in (("larger_abs_drdot_ddelta", "|d rdot/d delta|"),
                      ("larger_abs_dbetadot_ddelta", "|d betadot/d delta|")):
        if key in summary:
            parts = ", ".join(f"{x['label']} {x['s_start_m']:.0f}-{x['s_end_m']:.0f} m"
                              for x in summary[key]) or "no common samples"
            lines.append(f"  larger {name}: {parts}")
    return "\n".join(lines)


def default_window(scenario: Scenario, s_min: float, s_max: float) -> tuple[float, float]:
    """Where to look by default: from the first rear-axle-only patch to 105 m after its start
    (S2: the paper's 415-520 m), else the whole run ``(s_min, s_max)``."""
    rear = [p for p in scenario.patches if p.axle == "rear"]
    if not rear:
        return (s_min, s_max)
    start = min(p.start_m for p in rear)
    return (start, start + S2_REAR_WINDOW_M[1] - S2_REAR_WINDOW_M[0])


def analyse_runs(runs: dict[str, tuple[pd.DataFrame, Scenario]],
                 s_window: tuple[float, float] | None = None,
                 ) -> tuple[dict[str, pd.DataFrame], dict]:
    """The :func:`stability_table` of each run (label -> (trace, scenario)) and their
    :func:`summarise` over ``s_window`` (None: :func:`default_window` of the first run's
    scenario over the ``s`` the runs cover)."""
    tables = {label: stability_table(trace, sc) for label, (trace, sc) in runs.items()}
    if s_window is None:
        s_all = pd.concat([t["s_m"] for t in tables.values()])
        first = next(iter(runs.values()))[1]
        s_window = default_window(first, float(s_all.min()), float(s_all.max()))
    return tables, summarise(tables, s_window)


def per_step_table(tables: dict[str, pd.DataFrame]) -> pd.DataFrame:
    """All runs' tables in one, with the run's label in a column ``label``."""
    return pd.concat([t.assign(label=label) for label, t in tables.items()], ignore_index=True)
