"""What a run gives back: :class:`RunOutcome`, the trace's columns and frame, the messages that
say why a run ended, and the controller's reports as row and trace columns."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd

from drifteval.control import reports
from drifteval.scenario.scenarios import Scenario
from drifteval.sim import metrics as run_metrics
from drifteval.sim.period import DIVERGED_OTHER, R_DIVERGED_RADPS, V_DIVERGED_MPS
from drifteval.sim.status import RunStatus
from drifteval.vehicle import double_track as dt
from drifteval.vehicle import single_track

_STATE_COLUMNS = (
    ("X_m", dt.IX), ("Y_m", dt.IY), ("psi_rad", dt.IPSI), ("theta_rad", dt.ITHETA),
    ("vx_mps", dt.IVX), ("vy_mps", dt.IVY), ("r_radps", dt.IR),
    ("dFz_x_N", dt.IDFZX), ("dFz_y_N", dt.IDFZY),
    ("omega_fl_radps", 8), ("omega_fr_radps", 9), ("omega_rl_radps", 10), ("omega_rr_radps", 11),
)
INPUT_COLUMNS = ("delta_rad", "tau_eng_Nm", "tau_brake_fl_Nm", "tau_brake_fr_Nm",
                 "tau_brake_rl_Nm", "tau_brake_rr_Nm")
MU_COLUMNS = ("mu_fl", "mu_fr", "mu_rl", "mu_rr")

# The trace columns of a run with a real loop: the command decided at the instant (its end value,
# which acts latency_s later) and the measured single-track channels the controller saw.
LOOP_COLUMNS = tuple(f"cmd_{name}" for name in INPUT_COLUMNS) + (
    "meas_beta_rad", "meas_r_radps", "meas_V_mps", "meas_e_m", "meas_dphi_rad", "meas_s_m")
MEAS_INDEX = (single_track.IBETA, single_track.IR, single_track.IV, single_track.IE,
               single_track.IDPHI, single_track.IS)


@dataclass
class RunOutcome:
    status: RunStatus  # one of status.CLOSED_LOOP
    message: str  # why the run ended (always set)
    # metrics.METRIC_COLUMNS (``status`` as its plain string, ``wall_time_s`` the run's share of
    # the call that simulated it) plus the controller's summary keys
    metrics: dict[str, Any]
    trace: pd.DataFrame  # down-sampled time history (columns: drifteval.sim.closed_loop)
    # The controller's state after the run (for benchmarks and diagnostics; not serialised).
    final_state: Any = field(default=None, repr=False, compare=False)
    # The runs simulated in one call with this one (itself included), as positions in the list
    # run_batch or run_prepared was given: (i,) for a run simulated alone, (0,) from run().
    batch: tuple[int, ...] = (0,)


def controller_summary(ctrl, cstate, status: RunStatus, message: str, summary_of=None):
    """``(status, message, columns)``: the controller's summary as row columns in its namespace
    (:mod:`drifteval.control.reports`). A summary that raises ends an ``ok`` run as ``error``;
    one with a key or value that cannot be stored ends any run as ``error`` with why, without
    the controller's columns."""
    try:
        summary = (summary_of or ctrl.summary)(cstate)
    except Exception as exc:  # noqa: BLE001
        if status == RunStatus.OK:
            status = RunStatus.ERROR
            message = f"controller summary failed: {type(exc).__name__}: {exc}"
        return status, message, {}
    try:
        return status, message, reports.summary_columns(ctrl, summary)
    except reports.ReportError as err:
        return RunStatus.ERROR, str(err), {}


def info_trace(ctrl, columns: dict[str, list], status: RunStatus, message: str):
    """``(columns, status, message)``: the controller's info columns in its namespace; one that
    cannot be stored ends the run as ``error`` with why, and the trace keeps the harness's
    columns only."""
    try:
        return reports.trace_columns(ctrl, columns), status, message
    except reports.ReportError as err:
        return {}, RunStatus.ERROR, str(err)


def where_text(t: float, x: np.ndarray) -> str:
    return f"t = {t:.2f} s, s = {x[dt.IS]:.1f} m"


def diverged_message(code: int, t_bad: float, t: float, x: np.ndarray) -> str:
    which = "other car's plant" if code == DIVERGED_OTHER else "plant"
    return (f"{which} state diverged at t = {t_bad:.3f} s after {where_text(t, x)} "
            f"(non-finite or beyond {V_DIVERGED_MPS:g} m/s, {R_DIVERGED_RADPS:g} rad/s)")


def never_ran(status: RunStatus, message: str, t_end: float,
              period_s: float) -> tuple[RunStatus, str]:
    """``(status, message)`` of a run that ended at ``t_end``: ``void`` if the plant ended it
    (its end, the abort distance, a collision, a divergence) before the first control period
    was over, since the controller's first command never acted in full; the controller's own
    failures (``error``, ``solver_failed``) keep their status."""
    if status in (RunStatus.OK, RunStatus.DIVERGED) and t_end < period_s - 1e-9:
        return RunStatus.VOID, (f"the run never ran: it ended at t = {t_end:.3f} s, before its "
                                f"first control period of {period_s:g} s was over: {message}")
    return status, message


def end_message(x: np.ndarray, t: float, s_end: float, abort: float) -> str:
    if abs(x[dt.IE]) > abort:
        return f"aborted: |e| = {abs(x[dt.IE]):.2f} m > {abort:g} m at {where_text(t, x)}"
    return f"reached s = {s_end:g} m at t = {t:.2f} s"


def info_columns(infos: list[dict[str, Any]], raw: bool = False) -> dict[str, Any]:
    """Columns of a list of per-row dicts (keys in order of first appearance, nan if absent),
    as float arrays, or (``raw``) as lists of the values as given."""
    keys = list(dict.fromkeys(key for d in infos for key in d))
    if raw:
        return {key: [d.get(key, np.nan) for d in infos] for key in keys}
    return {key: np.array([d.get(key, np.nan) for d in infos], dtype=float) for key in keys}


def trace_frame(T, X, XST, U, MU, info: dict[str, np.ndarray], scenario: Scenario,
                 XO=None, info_o: dict[str, np.ndarray] | None = None) -> pd.DataFrame:
    """The trace (columns: :mod:`drifteval.sim.closed_loop`) from its rows as arrays: times
    ``(n,)``, plant states ``(n, 15)``, single-track states ``(n, 9)``, inputs ``(n, 6)``,
    frictions ``(n, 4)``, the controller's info columns, and with another car its states and
    its driver's info."""
    cols: dict[str, np.ndarray] = {
        "t_s": T,
        "s_m": X[:, dt.IS],
        "e_m": X[:, dt.IE],
        "lat_err_m": X[:, dt.IE] - scenario.e_ref_m,
        "beta_rad": XST[:, single_track.IBETA],
        "V_mps": XST[:, single_track.IV],
        "dphi_rad": XST[:, single_track.IDPHI],
    }
    cols.update({name: X[:, i] for name, i in _STATE_COLUMNS})
    cols.update({name: U[:, j] for j, name in enumerate(INPUT_COLUMNS)})
    cols.update({name: MU[:, j] for j, name in enumerate(MU_COLUMNS)})
    cols.update(info)
    if XO is not None:
        cols.update({
            "other_X_m": XO[:, dt.IX], "other_Y_m": XO[:, dt.IY],
            "other_psi_rad": XO[:, dt.IPSI], "other_s_m": XO[:, dt.IS],
            "other_e_m": XO[:, dt.IE], "other_theta_rad": XO[:, dt.ITHETA],
            "other_V_mps": np.hypot(XO[:, dt.IVX], XO[:, dt.IVY]),
            "other_beta_rad": np.arctan2(XO[:, dt.IVY], XO[:, dt.IVX]),
        })
        cols.update(info_o or {})
        p = scenario.vehicle
        cols["clearance_m"] = run_metrics.clearance(X, XO, p, p)
    return pd.DataFrame({key: np.array(v, dtype=float) for key, v in cols.items()})
