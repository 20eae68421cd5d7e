"""Morris screening of a finished ``[sensitivity]`` campaign.

A sensitivity study is an ordinary campaign (:mod:`drifteval.campaign.spec`, ``[sensitivity]``):
design point ``i`` of a seeded SALib Morris design is ice set ``i``, and every arm runs it. This
module reads such a folder back and computes, per arm and per output, the Morris statistics
(:func:`SALib.analyze.morris.analyze`): ``mu`` (mean elementary effect), ``mu_star`` (mean of
its absolute value: the importance), ``mu_star_conf`` (half-width of the bootstrap confidence
interval of ``mu_star``, seeded) and ``sigma`` (its standard deviation: non-linearity and
interactions). Elementary effects are SALib's unscaled ones, ``dY / dx`` with ``x`` the
parameter normalised to ``[0, 1]`` over its declared range, so ``mu_star`` is in the OUTPUT's
units per full range of the parameter, comparable across parameters of one output.

The problem and the design ``X`` are rebuilt from the folder's manifest (its ``spec_text``,
:func:`drifteval.campaign.folder.load_folder_campaign`) and :func:`drifteval.campaign.expand.design`;
rows are matched to design points by ``ice_set`` (and checked against their ``design_*``
columns, so a folder whose design would not reproduce is refused).

Outputs of a run (:func:`run_outputs`):

- whole run, from the row: ``max_abs_lat_err_m``, ``max_abs_beta_deg``, ``max_off_road_m`` and
  ``departed`` (0/1), every plant step (:mod:`drifteval.sim.metrics`);
- per patch region, from the stored trace (every ``trace_every``-th control instant; a spec for
  this analysis keeps ``trace_every = 1``, 50 Hz): ``<region>_max_abs_beta_deg``,
  ``<region>_max_abs_lat_err_m``, ``<region>_max_off_road_m``. Region ``j`` runs from the start
  of patch ``j`` to the start of the next one (the last to the end of the run); it is named by
  the patch's axle when the axles are distinct (S2: ``front`` 147-415 m, ``rear`` 415-600 m,
  ``both`` 600-800 m), else ``patch<j>``. A run that ended before a region (aborted at
  ``|e| > 20 m``) has NaN there.

Runs that are missing or did not end ``ok`` (``diverged``, ``solver_failed``, ``error``,
``timeout``, ...): a Morris trajectory needs all of its ``k + 1`` points, so with
``incomplete="drop"`` (default) every trajectory with such a point is left out of that arm's
analysis, and the same for a NaN output (per output); the result says how many were used and
which were dropped (``n_trajectories``, ``notes``). ``incomplete="refuse"`` raises
:class:`SensitivityError` naming the runs instead. Fewer than 2 complete trajectories: refused.

A control comes for free: a parameter that does not reach an arm (another arm's option) changes
nothing in that arm's runs, so its ``mu_star`` must be exactly 0 (``applies`` False); a nonzero
value means the runs are not deterministic.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np
import pandas as pd

from drifteval.campaign.aggregate import ENDED_STATUSES

if TYPE_CHECKING:
    from drifteval.campaign.spec import Campaign

INCOMPLETE_POLICIES = ("drop", "refuse")
WHOLE_RUN_OUTPUTS = ("max_abs_lat_err_m", "max_abs_beta_deg", "max_off_road_m", "departed")
REGION_METRICS = ("max_abs_beta_deg", "max_abs_lat_err_m", "max_off_road_m")
# The paper's S2 headline numbers (Sec. V-B, VI-A): (arm, output, paper value or None when the
# paper only says "slight"/"nothing off the road"). The headline figures are drawn from it,
# given to them as data.
HEADLINE = (
    ("mpc", "rear_max_abs_beta_deg", 40.0),
    ("mpc", "rear_max_abs_lat_err_m", 0.37),
    ("esc", "rear_max_abs_lat_err_m", 1.6),
    ("mpc", "front_max_abs_lat_err_m", None),
    ("mpc", "both_max_abs_lat_err_m", None),
    ("mpc", "max_off_road_m", 0.0),
    ("esc", "max_off_road_m", None),
)
NUM_RESAMPLES = 1000
CONF_LEVEL = 0.95
TABLE_COLUMNS = ("arm", "v_ref_mps", "output", "parameter", "applies", "mu", "mu_star", "mu_star_conf",
                 "sigma", "rank", "n_trajectories", "n_trajectories_design")


class SensitivityError(ValueError):
    """The folder cannot be analysed as asked (not a [sensitivity] campaign, too few complete
    trajectories, incomplete runs with ``incomplete="refuse"``, a design that does not match)."""


@dataclass
class SensitivityResult:
    """What :func:`analyse_folder` found.

    ``table``: one row per (arm, output, parameter), columns :data:`TABLE_COLUMNS`, sorted by
    arm, output and decreasing ``mu_star``; ``outputs``: one row per run (``run_id, arm,
    ice_set, status`` and every output); ``problem``: the SALib problem; ``X``: the design
    ``(n_points, k)``; ``notes``: what was left out and why."""

    campaign: str
    table: pd.DataFrame
    outputs: pd.DataFrame
    problem: dict[str, Any]
    X: np.ndarray
    notes: list[str] = field(default_factory=list)

    def top(self, arm: str, output: str, n: int = 5, v_ref_mps: float | None = None
            ) -> pd.DataFrame:
        """The ``n`` parameters of largest ``mu_star`` for one arm and output (at one speed:
        ``v_ref_mps``, None = the first)."""
        t = self.table
        if not len(t):
            return t
        speed = t["v_ref_mps"].min() if v_ref_mps is None else v_ref_mps
        sel = t[(t["arm"] == arm) & (t["output"] == output) & t["applies"]
                & np.isclose(t["v_ref_mps"], speed)]
        return sel.sort_values("mu_star", ascending=False).head(n)

    def headline(self, n: int = 5) -> pd.DataFrame:
        """The top ``n`` parameters of each headline output present (:data:`HEADLINE`): columns
        ``arm, output, paper, rank, parameter, mu_star, mu_star_conf, sigma, mu``."""
        frames = []
        for arm, output, paper in HEADLINE:
            top = self.top(arm, output, n)
            if len(top):
                top = top.assign(paper=paper)
                frames.append(top)
        if not frames:
            return pd.DataFrame(columns=["arm", "output", "paper", "rank", "parameter",
                                         "mu_star", "mu_star_conf", "sigma", "mu"])
        cols = ["arm", "output", "paper", "rank", "parameter", "mu_star", "mu_star_conf",
                "sigma", "mu"]
        return pd.concat(frames, ignore_index=True)[cols]


# -- outputs of the runs ----------------------------------------------------------------------


def regions(campaign: Campaign) -> list[tuple[str, float, float]]:
    """``(name, s_from_m, s_to_m)`` per ice patch, in order of ``s`` (module docstring).

    The region of a patch starts at the patch's lowest possible start (its ``start_m`` or the
    low end of a design range on it) and ends where the next one starts."""
    design = {n: (lo, hi) for n, lo, hi in campaign.sensitivity.parameters} if (
        campaign.sensitivity) else {}
    starts = []
    for j, p in enumerate(campaign.patches):
        lo = design.get(f"ice.patches[{j}].start_m", (p.start_m.low,))[0]
        starts.append((float(lo), j, p.axle))
    starts.sort()
    axles = [a for _, _, a in starts]
    named = len(set(axles)) == len(axles)
    out = []
    for k, (s0, j, axle) in enumerate(starts):
        s1 = starts[k + 1][0] if k + 1 < len(starts) else math.inf
        out.append((axle if named else f"patch{j}", s0, s1))
    return out


def trace_region_outputs(trace: pd.DataFrame, scenario, spans: list[tuple[str, float, float]]
                         ) -> dict[str, float]:
    """Per-region maxima of ``|beta|`` [deg], ``|e - e_ref|`` [m] and the body's distance beyond
    a road edge [m, 0 if inside] from a stored trace (its scenario gives the car and road)."""
    from drifteval.sim.metrics import corner_offsets
    from drifteval.vehicle import double_track as dt

    s = trace["s_m"].to_numpy(float)
    X = np.zeros((len(trace), dt.NX))
    X[:, dt.IE] = trace["e_m"].to_numpy(float)
    X[:, dt.ITHETA] = trace["theta_rad"].to_numpy(float)
    e_c = corner_offsets(X, scenario.vehicle)
    beyond = np.maximum(e_c - scenario.road.left_edge_m, scenario.road.right_edge_m - e_c).max(1)
    beta = np.degrees(np.abs(trace["beta_rad"].to_numpy(float)))
    lat = np.abs(trace["lat_err_m"].to_numpy(float))
    out = {}
    for name, s0, s1 in spans:
        m = (s >= s0) & (s < s1)
        have = bool(m.any())
        out[f"{name}_max_abs_beta_deg"] = float(beta[m].max()) if have else math.nan
        out[f"{name}_max_abs_lat_err_m"] = float(lat[m].max()) if have else math.nan
        out[f"{name}_max_off_road_m"] = float(max(0.0, beyond[m].max())) if have else math.nan
    return out


def run_outputs(folder: str | Path, campaign: Campaign | None = None) -> pd.DataFrame:
    """One row per stored run of ``folder``: ``run_id, arm, ice_set, status``, the whole-run
    outputs (:data:`WHOLE_RUN_OUTPUTS`) and the per-region ones (module docstring)."""
    from drifteval.campaign.folder import load_folder_campaign
    from drifteval.campaign.store import CampaignStore
    from drifteval.sim.closed_loop import read_trace

    folder = Path(folder)
    campaign = campaign or load_folder_campaign(folder)
    store = CampaignStore(folder)
    rows = store.read_rows().to_pandas()
    spans = regions(campaign)
    records = []
    for row in rows.to_dict("records"):
        rec = {k: row.get(k) for k in ("run_id", "arm", "v_ref_mps", "ice_set", "status")}
        for name in WHOLE_RUN_OUTPUTS:
            value = row.get(name)
            rec[name] = math.nan if value is None else float(value)
        path = store.trace_path(row["run_id"])
        region = {f"{n}_{m}": math.nan for n, _, _ in spans for m in REGION_METRICS}
        if path.exists():
            try:
                trace, scenario = read_trace(path, run_id=row["run_id"])
                region.update(trace_region_outputs(trace, scenario, spans))
            except (OSError, ValueError, KeyError) as err:  # a damaged trace: outputs stay NaN
                rec["trace_error"] = f"{type(err).__name__}: {err}"
        rec.update(region)
        records.append(rec)
    out = pd.DataFrame.from_records(records)
    if "trace_error" not in out:
        out["trace_error"] = None
    return out.sort_values(["arm", "ice_set"], ignore_index=True) if len(out) else out


# -- Morris ----------------------------------------------------------------------------------


def problem_of(campaign: Campaign) -> dict[str, Any]:
    """SALib's problem dict of the campaign's ``[sensitivity]`` (names and bounds, spec order)."""
    sens = campaign.sensitivity
    return {"num_vars": len(sens.parameters), "names": [n for n, _, _ in sens.parameters],
            "bounds": [[lo, hi] for _, lo, hi in sens.parameters]}


def _applies(parameter: str, arm: str, campaign: Campaign) -> bool:
    head = parameter.partition(".")[0]
    arm_names = {a.name for a in campaign.arms}
    return head not in arm_names or head == arm


def _describe_bad(status: pd.Series, points: np.ndarray) -> str:
    counts: dict[str, int] = {}
    for i in points:
        key = status.iloc[i] if isinstance(status.iloc[i], str) else "missing"
        counts[key] = counts.get(key, 0) + 1
    return ", ".join(f"{n} {k}" for k, n in sorted(counts.items()))


def _check_design(rows: pd.DataFrame, X: np.ndarray, campaign: Campaign) -> None:
    """The stored rows' ``design_*`` columns equal the rebuilt design (else the folder was run
    with another design: another SALib, or a spec whose text does not reproduce it)."""
    from drifteval.campaign.runner import design_column

    names = [n for n, _, _ in campaign.sensitivity.parameters]
    for k, name in enumerate(names):
        col = design_column(name)
        if col not in rows:
            raise SensitivityError(f"runs of {campaign.name} have no column {col}: not the rows "
                                   "of this [sensitivity] design")
        got = rows[col].to_numpy(float)
        want = X[rows["ice_set"].to_numpy(int), k]
        # integer MPC options are rounded in the run; the design column keeps the design value
        if not np.allclose(got, want, rtol=1e-12, atol=1e-12 * max(1.0, np.abs(want).max())):
            raise SensitivityError(f"{campaign.name}: column {col} differs from the design "
                                   "rebuilt from the manifest's spec; the folder was run with "
                                   "another design (another SALib version?)")


def analyse(campaign: Campaign, outputs: pd.DataFrame, *, columns: list[str] | None = None,
            incomplete: str = "drop", num_resamples: int = NUM_RESAMPLES,
            conf_level: float = CONF_LEVEL, rows: pd.DataFrame | None = None
            ) -> tuple[pd.DataFrame, list[str]]:
    """Morris statistics of ``outputs`` (:func:`run_outputs`) per arm and output column.

    Returns ``(table, notes)`` (:class:`SensitivityResult`). ``columns``: the outputs to
    analyse (default: every output column). ``rows``: the runs' rows, to check their design
    columns against the rebuilt design."""
    if campaign.sensitivity is None:
        raise SensitivityError(f"{campaign.name} has no [sensitivity] section")
    if incomplete not in INCOMPLETE_POLICIES:
        raise ValueError(f"incomplete must be one of {', '.join(INCOMPLETE_POLICIES)}, "
                         f"got {incomplete!r}")
    design = _design_of(campaign)
    if rows is not None and len(rows):
        _check_design(rows, design.X, campaign)
    if len(campaign.vehicle_grid) > 1 or len(campaign.other_grid) > 1:
        raise SensitivityError(f"{campaign.name}: [vehicle] or [other] grid axes (lists) make "
                               "several runs per design point and arm; use constants there")
    fixed = {"run_id", "arm", "v_ref_mps", "ice_set", "status", "trace_error"}
    columns = columns or [c for c in outputs.columns if c not in fixed]
    notes: list[str] = []
    records = []
    for arm, speed in [(a, v) for a in campaign.arm_names for v in campaign.v_ref_mps]:
        runs = _arm_runs(campaign, design, outputs, arm, speed, incomplete, notes)
        for col in columns:
            records += _morris_records(campaign, design, runs, col, notes, num_resamples,
                                       conf_level)
    return _ranked(records, notes), notes


class _Design(NamedTuple):
    """A campaign's Morris design: SALib's ``problem``, the points ``X: (r (k+1), k)`` (row
    ``i`` is ice set ``i``), ``size = k + 1`` points per trajectory, ``r`` trajectories."""

    problem: dict
    X: np.ndarray
    size: int
    trajectories: int
    levels: int


class _ArmRuns(NamedTuple):
    """One arm's runs at one speed, indexed by ice set (design point), and the trajectories
    left out because a run of theirs is lost or missing."""

    arm: str
    speed: float
    label: str  # the arm, with the speed when the campaign has several
    runs: pd.DataFrame
    lost_trajectories: list[int]


def _design_of(campaign: Campaign) -> _Design:
    from drifteval.campaign import expand

    sens = campaign.sensitivity
    return _Design(problem_of(campaign), expand.design(campaign), len(sens.parameters) + 1,
                   sens.trajectories, sens.levels)


def _arm_runs(campaign: Campaign, design: _Design, outputs: pd.DataFrame, arm: str,
              speed: float, incomplete: str, notes: list[str]) -> _ArmRuns:
    """The runs of ``arm`` at ``speed``. A run the controller or plant ended is an outcome (its
    outputs up to its end count); only a run the harness lost, or a missing one, leaves its
    trajectory out (a note), or with ``incomplete="refuse"`` raises."""
    mine = outputs[(outputs["arm"] == arm) & np.isclose(outputs["v_ref_mps"], speed)]
    mine = mine.set_index("ice_set")
    label = f"{arm} at {speed:g} m/s" if len(campaign.v_ref_mps) > 1 else arm
    status = mine["status"].reindex(range(len(design.X)))
    counted = status.isin(("ok", *ENDED_STATUSES)).to_numpy()
    bad_points = np.flatnonzero(~counted | status.isna().to_numpy())
    if len(bad_points) and incomplete == "refuse":
        shown = ", ".join(f"set {i} ({status.iloc[i] if isinstance(status.iloc[i], str) else 'missing'})"
                          for i in bad_points[:10])
        raise SensitivityError(f"{campaign.name}: arm {label!r} has {len(bad_points)} design "
                               f"point(s) without an ok or controller-ended run: {shown}; resume the campaign "
                               "(--retry-failed) or analyse with incomplete='drop'")
    lost = sorted({int(i) // design.size for i in bad_points})
    if lost:
        notes.append(f"{label}: trajectories {lost} left out (a run missing or not "
                     f"ok: {_describe_bad(status, bad_points)})")
    return _ArmRuns(arm, speed, label, mine, lost)


def _morris_records(campaign: Campaign, design: _Design, runs: _ArmRuns, col: str,
                    notes: list[str], num_resamples: int, conf_level: float) -> list[dict]:
    """Morris statistics of output ``col`` of one arm's runs, a record per parameter, over the
    trajectories with a value at every point; none (a note) with fewer than two of them."""
    from SALib.analyze import morris

    size, n_points = design.size, len(design.X)
    mine = runs.runs
    y = mine[col].reindex(range(n_points)).to_numpy(float) if col in mine else np.full(
        n_points, np.nan)
    keep = []
    nan_traj = []
    for t in range(design.trajectories):
        if t in runs.lost_trajectories:
            continue
        if not np.all(np.isfinite(y[t * size:(t + 1) * size])):
            nan_traj.append(t)
            continue
        keep.append(t)
    if nan_traj:
        notes.append(f"{runs.label} {col}: trajectories {nan_traj} left out (no value: the run "
                     "ended before the region)")
    if len(keep) < 2:
        notes.append(f"{runs.label} {col}: {len(keep)} complete trajectory(ies), not analysed")
        return []
    idx = np.concatenate([np.arange(t * size, (t + 1) * size) for t in keep])
    res = morris.analyze(design.problem, design.X[idx], y[idx], num_resamples=num_resamples,
                         conf_level=conf_level, num_levels=design.levels,
                         seed=campaign.seed % 2**32)
    return [{"arm": runs.arm, "v_ref_mps": float(runs.speed), "output": col, "parameter": name,
             "applies": _applies(name, runs.arm, campaign),
             "mu": float(res["mu"][j]), "mu_star": float(res["mu_star"][j]),
             "mu_star_conf": float(res["mu_star_conf"][j]),
             "sigma": float(res["sigma"][j]), "n_trajectories": len(keep),
             "n_trajectories_design": design.trajectories}
            for j, name in enumerate(design.problem["names"])]


def _ranked(records: list[dict], notes: list[str]) -> pd.DataFrame:
    """The table of :func:`analyse`: per arm, speed and output the parameters by falling mu*,
    ranked; a note if a parameter moved an arm it does not apply to."""
    table = pd.DataFrame.from_records(records, columns=[c for c in TABLE_COLUMNS if c != "rank"])
    if not len(table):
        return table
    table = table.sort_values(["arm", "v_ref_mps", "output", "mu_star"],
                              ascending=[True, True, True, False], ignore_index=True)
    table["rank"] = table.groupby(["arm", "v_ref_mps", "output"]).cumcount() + 1
    leak = table[~table["applies"] & (table["mu_star"] > 0)]
    if len(leak):
        worst = leak.sort_values("mu_star").iloc[-1]
        notes.append(f"parameters of other arms moved an arm's output (not deterministic?): "
                     f"max mu* {worst.mu_star:.3g} of {worst.parameter} on {worst.arm} "
                     f"{worst.output}")
    return table[list(TABLE_COLUMNS)]


def analyse_folder(folder: str | Path, *, columns: list[str] | None = None,
                   incomplete: str = "drop", num_resamples: int = NUM_RESAMPLES,
                   conf_level: float = CONF_LEVEL) -> SensitivityResult:
    """Morris analysis of the [sensitivity] campaign stored in ``folder`` (module docstring).

    Raises :class:`SensitivityError` for a folder without a [sensitivity] spec, a design that
    does not match its rows, too few complete trajectories, or (``incomplete="refuse"``) any
    design point without an ok or controller-ended run."""
    from drifteval.campaign.folder import load_folder_campaign
    from drifteval.campaign.store import CampaignStore

    folder = Path(folder)
    campaign = load_folder_campaign(folder)
    if campaign.sensitivity is None:
        raise SensitivityError(f"{folder}: the campaign has no [sensitivity] section")
    rows = CampaignStore(folder).read_rows().to_pandas()
    outputs = run_outputs(folder, campaign)
    table, notes = analyse(campaign, outputs, columns=columns, incomplete=incomplete,
                           num_resamples=num_resamples, conf_level=conf_level, rows=rows)
    if not len(table):
        raise SensitivityError(f"{folder}: nothing to analyse ({'; '.join(notes) or 'no runs'})")
    return SensitivityResult(campaign=campaign.name, table=table, outputs=outputs,
                             problem=problem_of(campaign), X=campaign_design(campaign),
                             notes=notes)


def campaign_design(campaign: Campaign) -> np.ndarray:
    from drifteval.campaign import expand

    return np.array(expand.design(campaign), copy=True)


def write_tables(result: SensitivityResult, folder: str | Path) -> list[Path]:
    """``sensitivity.{parquet,csv,md}`` (the full table) and ``sensitivity_headline.md`` into
    ``folder`` (e.g. the campaign's ``tables/``); returns the paths."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    paths = [folder / "sensitivity.parquet", folder / "sensitivity.csv",
             folder / "sensitivity.md", folder / "sensitivity_headline.md"]
    result.table.to_parquet(paths[0], index=False)
    result.table.to_csv(paths[1], index=False)
    paths[2].write_text(_markdown(result.table, result.notes), encoding="utf-8")
    paths[3].write_text(_markdown(result.headline(), result.notes), encoding="utf-8")
    return paths


def _markdown(frame: pd.DataFrame, notes: list[str]) -> str:
    lines = ["| " + " | ".join(frame.columns) + " |", "|" + "---|" * len(frame.columns)]
    for row in frame.itertuples(index=False):
        lines.append("| " + " | ".join(_cell(v) for v in row) + " |")
    lines += [""] + [f"- {n}" for n in notes]
    return "\n".join(lines) + "\n"


def _cell(v: Any) -> str:
    if isinstance(v, float):
        return "" if math.isnan(v) else f"{v:.4g}"
    return str(v)


def to_json(result: SensitivityResult) -> str:
    """The table and notes as JSON (for ``drifteval sensitivity --json``)."""
    return json.dumps({"campaign": result.campaign, "notes": result.notes,
                       "table": result.table.to_dict("records")}, indent=1)
