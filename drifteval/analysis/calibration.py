"""Calibration of drifteval's unknowns against the paper's SINGLE-RUN numbers.

The paper publishes no car, tyre, ESC or MPC numbers. A calibration chooses values for the few
unknowns that the screening (:mod:`drifteval.analysis.sensitivity`) found to matter, each inside
its justified range, so that drifteval's S1, S2 and S3 runs reproduce the paper's single runs
(Sec. V, VI-A). Table I (Sec. VI-B) is NOT in the objective: it is the held-out check.

A calibration spec (TOML)::

    [calibration]
    name = "lc500-paper"        # results/calibration-<name>/
    seed = 1313                 # TPE is seeded per trial from (seed, trial number)
    trials = 40                 # total trials (a resume continues up to it)
    startup_trials = 12         # random trials before TPE models the objective
    preset = "lc500"            # the car the trials start from (PRESETS)
    description = "..."

    [calibration.parameters]    # name = [low, high] or [low, high, "log"]
    "vehicle.C_r" = [80e3, 160e3]      # a VehicleParams field (both arms' car)
    "mpc.S_delta" = [0.1, 3.0, "log"]  # an option of the mpc (or esc) controller
    "s2.patches[1].length_m" = [5, 15] # a length of an S2 ice patch (S2 runs only)

    [calibration.fixed]         # optional constants of the same names

Each trial is three ordinary campaigns under ``results/calibration-<name>/trials/``, built as
data (:func:`trial_specs`) and validated like any campaign spec, then launched with
:func:`drifteval.campaign.launch.launch`, so their rows and traces are stored, resumable and
queryable: ``s2-<hash>`` (S2 at 25 m/s, the paper's patch positions, mpc and esc),
``s1-<hash>`` (S1 at 32 m/s, mpc) and ``s3-<hash>`` (S3 at 25 m/s, mpc), ``<hash>`` a hash of
the trial's values. The optuna study lives in ``optuna.journal`` (a journal file: appends only,
so a killed process loses at most the trial it was running); ``trials.parquet`` / ``trials.md``
list every trial with its values, objective terms, folders and CPU time.

Resume = run the same spec again: finished trials are kept, a trial left RUNNING by a killed
process is evaluated again with its stored values (its finished runs are found in its folders),
and new trials are asked until ``trials`` are complete. Trial ``n`` is proposed by a TPE sampler
seeded with ``(seed, n)`` from the trials completed before it, so an interrupted and resumed
calibration proposes what an uninterrupted one would.

The objective (:data:`TARGETS`, :func:`objective_terms`) is a sum of squared, scaled misses,
each term from one paper statement (scales are what we call "close"; estimates):

- S2 rear patch (Sec. V-B, VI-A): MPC max |beta| 40 deg (scale 5 deg), MPC max
  |e - e_ref| 0.37 m (0.1 m), ESC max |e - e_ref| 1.6 m (0.2 m), all between 415 m and 600 m;
- S2 front and both-axle patches: "slight" corrections: MPC max |e - e_ref| after each, above
  0.4 m penalised (0.1 m); nothing off the road: MPC max off road above 0 (0.1 m);
- S1 (Sec. V-A): slows below 28 m/s (min speed above 28 penalised, 0.5 m/s) and holds the lane
  (max |e - e_ref| above 0.5 m penalised, 0.2 m);
- S3 (Sec. V-C): escapes to the right off the road, 6.3 m off (2 m), with a large drift (53 deg,
  10 deg); no collision (a collision costs 25).

A run that does not end ``ok`` adds :data:`FAILED_RUN_PENALTY`.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import sys
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Callable, Literal, Union

import numpy as np
from pydantic import AfterValidator, Discriminator, Field, Tag, ValidationError

from drifteval._io import json_safe
from drifteval._lock import try_lock, unlock
from drifteval.campaign.hashing import canonical_hash
from drifteval.campaign.spec.models import TAG, Number, Table, Text, integer, refuse, translate
from drifteval.campaign.spec.types import show, spec_key
from drifteval.vehicle import params as vehicle_params

_PATCH = re.compile(r"s2\.patches\[(\d)\]\.length_m")
S2_PATCHES = (("front", 147.0), ("rear", 415.0), ("both", 600.0))  # paper Sec. V-B
S2_DEFAULT_LENGTH_M = 10.0
FAILED_RUN_PENALTY = 100.0
COLLISION_PENALTY = 25.0
MAX_TRIALS = 10_000


class CalibrationError(ValueError):
    """A bad calibration spec or folder: ``<source>: <key>: <what is wrong>``."""


@dataclass(frozen=True)
class Target:
    """One term of the objective: ``((value - paper) / scale)^2`` (``kind = "target"``), or
    only the excess above (``"upper"``) or below (``"lower"``) ``paper``."""

    name: str  # the output it reads (:func:`trial_outputs`)
    paper: float
    scale: float
    kind: str
    source: str


TARGETS = (
    Target("s2_mpc_rear_max_abs_beta_deg", 40.0, 5.0, "target", "Sec. V-B: 40 deg, 415-500 m"),
    Target("s2_mpc_rear_max_abs_lat_err_m", 0.37, 0.1, "target", "Sec. V-B: 37 cm"),
    Target("s2_esc_rear_max_abs_lat_err_m", 1.6, 0.2, "target", "Sec. VI-A: 1.6 m (4x MPC)"),
    Target("s2_mpc_front_max_abs_lat_err_m", 0.4, 0.1, "upper", "Sec. V-B: slight correction"),
    Target("s2_mpc_both_max_abs_lat_err_m", 0.4, 0.1, "upper", "Sec. V-B: behaves similarly"),
    Target("s2_mpc_max_off_road_m", 0.0, 0.1, "upper", "Sec. V-B: stays on the road"),
    Target("s1_mpc_min_speed_mps", 28.0, 0.5, "upper", "Sec. V-A: slows below 28 m/s"),
    Target("s1_mpc_max_abs_lat_err_m", 0.5, 0.2, "upper", "Sec. V-A: holds the lane"),
    Target("s3_mpc_right_off_road_m", 6.3, 2.0, "target", "Sec. V-C: right, ~6.3 m off road"),
    Target("s3_mpc_max_abs_beta_deg", 53.0, 10.0, "target", "Sec. V-C: 53 deg"),
)


@dataclass(frozen=True)
class Parameter:
    name: str
    low: float
    high: float
    log: bool = False


@dataclass(frozen=True)
class CalibrationSpec:
    name: str
    seed: int
    trials: int
    startup_trials: int
    preset: str
    parameters: tuple[Parameter, ...]
    fixed: tuple[tuple[str, float], ...] = ()
    description: str = ""
    jobs: int = 1
    source: str = "<calibration>"
    text: str = dataclasses.field(default="", repr=False)

    @property
    def folder_name(self) -> str:
        return f"calibration-{self.name}"


# -- the spec -----------------------------------------------------------------------------------


def load_calibration(path: str | Path) -> CalibrationSpec:
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as err:
        raise CalibrationError(f"{path}: cannot be read ({err})") from None
    return parse_calibration(text, str(path))


def parse_calibration(text: str, source: str = "<calibration>") -> CalibrationSpec:
    """Validate a calibration spec (module docstring): its shape by the models below, then the
    parameter names, and that every trial's campaigns are valid specs at every corner of the
    ranges."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise CalibrationError(f"{source}: TOML syntax error: {err}") from None
    try:
        cal = _CalibrationFile.model_validate(data).calibration
    except ValidationError as err:
        key, message = translate(err.errors(include_url=False)[0], data, root=_CalibrationFile,
                                 tables=_TABLES)
        raise CalibrationError(f"{source}: {key}: {message}") from None
    for name in cal.parameters:
        _check_name(name, source, ("calibration", "parameters", name))
    for name in cal.fixed:
        if name in cal.parameters:
            _fail(source, ("calibration", "fixed", name), "is also a parameter")
        _check_name(name, source, ("calibration", "fixed", name))
    parameters = tuple(Parameter(name, *bounds[:2], len(bounds) == 3)
                       for name, bounds in cal.parameters.items())
    spec = CalibrationSpec(name=cal.name, seed=cal.seed, trials=cal.trials,
                           startup_trials=cal.startup_trials, preset=cal.preset,
                           parameters=parameters, fixed=tuple(sorted(cal.fixed.items())),
                           description=cal.description, jobs=cal.jobs, source=source, text=text)
    # every corner must make valid campaigns (car bounds, option ranges, patches on the road)
    from drifteval.campaign.spec import SpecError

    for corner in ({p.name: p.low for p in parameters}, {p.name: p.high for p in parameters}):
        try:
            trial_campaigns(spec, corner)
        except SpecError as err:
            _fail(source, ("calibration", "parameters"), f"a range leaves what is allowed: {err}")
    return spec


# The spec's shape (pydantic models; their errors are worded by the campaign spec's translator).
_TABLES = (("calibration", "parameters"), ("calibration", "fixed"))
_RANGE_FORMS = '[low, high] or [low, high, "log"]'


def _range_form(value: Any) -> str | None:
    return TAG + ("log" if len(value) == 3 else "linear") if isinstance(value, list) else None


def _increasing(bounds: Any) -> tuple:
    """A range's low end is below its high end, and above 0 on a log scale."""
    if not bounds[0] < bounds[1]:
        raise refuse(f"must be {_RANGE_FORMS} with low < high, got {show(list(bounds))}")
    if len(bounds) == 3 and bounds[0] <= 0.0:
        raise refuse(f"a log range needs low > 0, got {show(list(bounds))}")
    return tuple(bounds)


Range = Annotated[
    Union[Annotated[list[Number], Field(min_length=2, max_length=2,
                                        description=f"{_RANGE_FORMS} with low < high"),
                    Tag(TAG + "linear")],
          Annotated[tuple[Number, Number, Literal["log"]], Tag(TAG + "log")]],
    Discriminator(_range_form, custom_error_type="value_form",
                  custom_error_message=f"must be {_RANGE_FORMS}",
                  custom_error_context={"forms": _RANGE_FORMS}),
    AfterValidator(_increasing)]
Preset = Literal[tuple(vehicle_params.PRESETS)]
FolderName = Annotated[str, Field(strict=True, pattern=r"^[A-Za-z0-9][A-Za-z0-9._-]{0,80}$",
                                  description="a folder name of letters, digits, '.', '_' and "
                                              "'-' (at most 81, not starting with '.', '_' or "
                                              "'-')")]
Parameters = Annotated[dict[str, Range], Field(
    min_length=1, description=f"a table naming at least one parameter: name = {_RANGE_FORMS}")]


class _Calibration(Table):
    name: FolderName  # results/calibration-<name>/
    seed: integer(0, 2**63 - 1)
    trials: integer(1, MAX_TRIALS)
    startup_trials: integer(1, MAX_TRIALS) = 10
    preset: Preset = vehicle_params.DEFAULT_PRESET
    description: Text = ""
    jobs: integer(1, 256) = 1
    parameters: Parameters
    fixed: dict[str, Number] = {}


class _CalibrationFile(Table):
    calibration: _Calibration


def _fail(source: str, loc: tuple, message: str):
    raise CalibrationError(f"{source}: {spec_key(loc, _TABLES)}: {message}")


def _check_name(name: str, source: str, loc: tuple) -> None:
    head, _, tail = name.partition(".")
    if head == "vehicle":
        if tail not in vehicle_params.FIELDS:
            _fail(source, loc, "unknown vehicle field; allowed: "
                  f"{', '.join(vehicle_params.FIELDS)}")
    elif head in ("mpc", "esc"):
        from drifteval.control.registry import resolve

        declared = {o.name: o for o in resolve(head).options}
        if tail not in declared or declared[tail].kind not in ("float", "int"):
            _fail(source, loc, f"unknown numeric option of {head}")
    elif head == "s2":
        m = _PATCH.fullmatch(name)
        if not m or int(m.group(1)) >= len(S2_PATCHES):
            _fail(source, loc, "must be s2.patches[j].length_m with j in 0, 1, 2 (front, rear, "
                  "both)")
    else:
        _fail(source, loc, "must be vehicle.<field>, mpc.<option>, esc.<option> or "
              "s2.patches[j].length_m")


# -- one trial: three campaigns ---------------------------------------------------------------


def split_values(values: dict[str, float]) -> tuple[dict, dict, dict, dict]:
    """``(car fields, mpc options, esc options, S2 patch lengths by index)`` of a trial."""
    car, mpc, esc, lengths = {}, {}, {}, {}
    for name, value in values.items():
        head, _, tail = name.partition(".")
        if head == "vehicle":
            car[tail] = value
        elif head == "mpc":
            mpc[tail] = value
        elif head == "esc":
            esc[tail] = value
        else:
            lengths[int(_PATCH.fullmatch(name).group(1))] = value
    return car, mpc, esc, lengths


def _options(opts: dict[str, float], controller: str) -> dict[str, Any]:
    from drifteval.control.registry import resolve

    kinds = {o.name: o.kind for o in resolve(controller).options}
    return {k: int(round(v)) if kinds.get(k) == "int" else float(v) for k, v in opts.items()}


def trial_specs(spec: CalibrationSpec, values: dict[str, float]) -> dict[str, dict[str, Any]]:
    """The campaign specs of a trial with ``values`` (fixed ones added), as the tables a TOML
    spec reads as (:func:`drifteval.campaign.spec.campaign_from_data`): kind -> spec."""
    values = {**dict(spec.fixed), **values}
    car, mpc, esc, lengths = split_values(values)
    tag = canonical_hash({"preset": spec.preset, "values": values})[:10]
    vehicle = {"preset": spec.preset, **{k: float(v) for k, v in sorted(car.items())}}
    arms = {"mpc": {"controller": "mpc", "options": dict(sorted(_options(mpc, "mpc").items()))},
            "esc": {"controller": "esc", "options": dict(sorted(_options(esc, "esc").items()))}}

    def campaign(kind: str, v_ref: float, trace_every: int, what: str) -> dict[str, Any]:
        return {"campaign": {"name": f"{kind}-{tag}", "seed": spec.seed,
                             "trace_every": trace_every,
                             "description": f"calibration {spec.name}: {what}"},
                "scenario": {"kind": kind}, "ice": {"sets": 1},
                "grid": {"controller": ["mpc"], "v_ref_mps": [v_ref]},
                "vehicle": vehicle, "arms": {"mpc": arms["mpc"]}}

    s2 = campaign("s2", 25.0, 1, "S2 at 25 m/s, paper patch positions")
    s2["scenario"].update(distance_m=800.0, abort_lat_err_m=20.0)
    s2["ice"].update(mu=0.1, patches=[
        {"axle": axle, "start_m": start, "length_m": float(lengths.get(j, S2_DEFAULT_LENGTH_M))}
        for j, (axle, start) in enumerate(S2_PATCHES)])
    s2["grid"]["controller"].append("esc")
    s2["arms"]["esc"] = arms["esc"]
    return {"s2": s2, "s1": campaign("s1", 32.0, 5, "S1 at 32 m/s"),
            "s3": campaign("s3", 25.0, 1, "S3 at 25 m/s")}


def trial_spec_texts(spec: CalibrationSpec, values: dict[str, float]) -> dict[str, str]:
    """The campaign specs (TOML) of a trial with ``values``: kind -> text, what each trial
    folder's manifest stores."""
    from drifteval.campaign.spec import to_toml

    head = (f"# calibration {spec.name}: trial values "
            f"{json.dumps({**dict(spec.fixed), **values}, sort_keys=True)}\n")
    return {kind: head + to_toml(data) for kind, data in trial_specs(spec, values).items()}


def trial_campaigns(spec: CalibrationSpec, values: dict[str, float]) -> dict[str, Any]:
    """The trial's campaigns (validated :class:`~drifteval.campaign.spec.Campaign`), by kind."""
    from drifteval.campaign.spec import campaign_from_data

    texts = trial_spec_texts(spec, values)
    return {kind: campaign_from_data(data, f"<calibration {spec.name} {kind}>", text=texts[kind])
            for kind, data in trial_specs(spec, values).items()}


# -- outputs and objective ----------------------------------------------------------------------


def _off_road_sides(trace, scenario) -> tuple[float, float]:
    """(beyond the right edge, beyond the left edge) of the body's corners over a trace [m]."""
    from drifteval.sim.metrics import corner_offsets
    from drifteval.vehicle import double_track as dt

    X = np.zeros((len(trace), dt.NX))
    X[:, dt.IE] = trace["e_m"].to_numpy(float)
    X[:, dt.ITHETA] = trace["theta_rad"].to_numpy(float)
    e_c = corner_offsets(X, scenario.vehicle)
    right = float(max(0.0, np.max(scenario.road.right_edge_m - e_c)))
    left = float(max(0.0, np.max(e_c - scenario.road.left_edge_m)))
    return right, left


def trial_outputs(folders: dict[str, Path]) -> dict[str, Any]:
    """The outputs the objective reads (:data:`TARGETS`), from the trial's campaign folders
    (``folders``: scenario kind, ``"s1"``, ``"s2"`` or ``"s3"``, -> its folder).

    Returns a flat dict; for every stored run, with ``<pre> = <kind>_<arm>_``:

    - ``<pre>max_abs_lat_err_m``, ``max_abs_beta_deg``, ``max_off_road_m``, ``min_speed_mps``,
      ``collided``, ``departed``, ``wall_time_s``: the row's metrics as floats (NaN where the
      row has none; ``collided`` and ``departed`` 0.0 or 1.0);
    - ``<pre>right_off_road_m``, ``<pre>left_off_road_m``: how far the body got beyond the
      right and the left road edge over the trace [m, 0 if never];
    - S2 only: ``<pre><region>_max_abs_beta_deg``, ``_max_abs_lat_err_m``, ``_max_off_road_m``
      per ice-patch region (:func:`drifteval.analysis.sensitivity.trace_region_outputs`, NaN
      for a region the run did not reach);

    and ``n_failed`` (how many runs are not ``ok``) and ``run_ids`` (every run read, in the
    folders' order; a list, the only value that is not a number). A folder with several runs
    of one arm keeps the last one's values."""
    from drifteval.analysis.sensitivity import regions, trace_region_outputs
    from drifteval.campaign.folder import load_folder_campaign
    from drifteval.campaign.store import CampaignStore
    from drifteval.sim.closed_loop import read_trace

    out: dict[str, Any] = {"n_failed": 0, "run_ids": []}
    for kind, folder in folders.items():
        store = CampaignStore(folder)
        rows = store.read_rows().to_pylist()
        campaign = load_folder_campaign(folder)
        for row in rows:
            arm = row["arm"]
            out["run_ids"].append(row["run_id"])
            if row["status"] != "ok":
                out["n_failed"] += 1
            pre = f"{kind}_{arm}_"
            for key in ("max_abs_lat_err_m", "max_abs_beta_deg", "max_off_road_m",
                        "min_speed_mps", "collided", "departed", "wall_time_s"):
                value = row.get(key)
                out[pre + key] = float(value) if value is not None else math.nan
            trace, scenario = read_trace(store.trace_path(row["run_id"]),
                                          run_id=row["run_id"])
            if kind == "s2":
                spans = regions(campaign)
                for k, v in trace_region_outputs(trace, scenario, spans).items():
                    out[pre + k] = v
            right, left = _off_road_sides(trace, scenario)
            out[pre + "right_off_road_m"], out[pre + "left_off_road_m"] = right, left
    return out


def objective_terms(outputs: dict[str, Any]) -> dict[str, float]:
    """Each :data:`TARGETS` term of ``outputs`` (a missing or NaN output costs
    :data:`FAILED_RUN_PENALTY`), plus ``collision`` and ``failed_runs``."""
    terms = {}
    for t in TARGETS:
        value = outputs.get(t.name, math.nan)
        if value is None or not math.isfinite(value):
            terms[t.name] = FAILED_RUN_PENALTY
            continue
        miss = value - t.paper
        if t.kind == "upper":
            miss = max(0.0, miss)
        elif t.kind == "lower":
            miss = min(0.0, miss)
        terms[t.name] = (miss / t.scale) ** 2
    terms["collision"] = COLLISION_PENALTY * float(bool(outputs.get("s3_mpc_collided", 0.0)))
    terms["failed_runs"] = FAILED_RUN_PENALTY * float(outputs.get("n_failed", 0))
    return terms


# -- the study ----------------------------------------------------------------------------------


@dataclass
class CalibrationReport:
    folder: Path
    n_complete: int
    best_number: int | None
    best_value: float | None
    best_values: dict[str, float]
    table: Any  # pandas DataFrame of every trial (trials.parquet)
    cpu_s: float  # CPU time of the trials run by this call
    notes: list[str] = field(default_factory=list)


def _sampler(spec: CalibrationSpec, number: int):
    import optuna

    seed = int(np.random.SeedSequence([spec.seed, number]).generate_state(1)[0])
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        return optuna.samplers.TPESampler(seed=seed, n_startup_trials=spec.startup_trials,
                                          multivariate=True)


def _distributions(spec: CalibrationSpec) -> dict[str, Any]:
    import optuna

    return {p.name: optuna.distributions.FloatDistribution(p.low, p.high, log=p.log)
            for p in spec.parameters}


def _storage(folder: Path):
    import optuna
    from optuna.storages.journal import JournalFileBackend

    return optuna.storages.JournalStorage(JournalFileBackend(str(folder / "optuna.journal")))


def _lock(folder: Path) -> int:
    fd = try_lock(folder / "calibration.lock", mode=0o600)
    if fd is None:
        raise CalibrationError(f"{folder} is used by another calibration process")
    return fd


def evaluate(spec: CalibrationSpec, values: dict[str, float], trials_dir: Path, *,
             jobs: int = 1, log: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Run (or resume) the trial's three campaigns under ``trials_dir`` and return
    ``{"outputs", "terms", "value", "folders", "cpu_s"}``."""
    from drifteval.campaign.launch import launch

    log = log or (lambda text: None)
    cpu0 = time.process_time()
    children0 = os.times()
    folders = {}
    for kind, campaign in trial_campaigns(spec, values).items():
        rep = launch(campaign, trials_dir, jobs=jobs, log=log)
        if rep.interrupted:  # Ctrl-C: no objective from a partial folder; the trial stays
            raise KeyboardInterrupt  # RUNNING, and the next calibrate() resumes it
        folders[kind] = rep.folder
    outputs = trial_outputs(folders)
    terms = objective_terms(outputs)
    t1 = os.times()
    cpu = (time.process_time() - cpu0) + (t1.children_user - children0.children_user) + (
        t1.children_system - children0.children_system)
    return {"outputs": outputs, "terms": terms, "value": float(sum(terms.values())),
            "folders": {k: str(v) for k, v in folders.items()}, "cpu_s": cpu}


def calibrate(spec: CalibrationSpec, results: str | Path = "results", *,
              trials: int | None = None, log: Callable[[str], None] | None = None
              ) -> CalibrationReport:
    """Run (or resume) the calibration ``spec`` into ``results/calibration-<name>/`` up to
    ``trials`` complete trials (default: the spec's); module docstring."""
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    log = log or (lambda text: print(text, file=sys.stderr, flush=True))
    folder = Path(results) / spec.folder_name
    folder.mkdir(parents=True, exist_ok=True)
    fd = _lock(folder)
    try:
        meta_path = folder / "calibration.json"
        meta = {"name": spec.name, "spec_text": spec.text, "source": spec.source,
                "targets": [dataclasses.asdict(t) for t in TARGETS]}
        if meta_path.exists():
            old = json.loads(meta_path.read_text())
            if old.get("spec_text") != spec.text and _core(old.get("spec_text", "")) != _core(
                    spec.text):
                raise CalibrationError(f"{folder} holds another calibration spec; use another "
                                       "[calibration].name")
        else:
            _write_json(meta_path, meta)
        storage = _storage(folder)
        study = optuna.create_study(study_name=spec.name, storage=storage, direction="minimize",
                                    load_if_exists=True, sampler=_sampler(spec, 0))
        trials_dir = folder / "trials"
        want = spec.trials if trials is None else trials
        cpu_total = 0.0
        notes = []
        dists = _distributions(spec)
        # trials a killed process left RUNNING: evaluate them again with their stored values
        for t in study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.RUNNING,)):
            log(f"trial {t.number}: resuming (left running by an interrupted calibration)")
            res = evaluate(spec, dict(t.params), trials_dir, jobs=spec.jobs)
            _tell(storage, study, t.number, res)
            cpu_total += res["cpu_s"]
            notes.append(f"trial {t.number} resumed")
        while _n_complete(study) < want:
            number = len(study.trials)
            study.sampler = _sampler(spec, number)
            trial = study.ask(dists)
            values = dict(trial.params)
            log(f"trial {trial.number}: {json.dumps(_rounded(values))}")
            res = evaluate(spec, values, trials_dir, jobs=spec.jobs)
            _tell(storage, study, trial.number, res)
            cpu_total += res["cpu_s"]
            log(f"trial {trial.number}: objective {res['value']:.3f} ({res['cpu_s']:.0f} s CPU); "
                + ", ".join(f"{k} {v:.2f}" for k, v in res["terms"].items() if v > 0.005))
            write_trials_table(study, folder)
        table = write_trials_table(study, folder)
        done = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE]
        best = min(done, key=lambda t: t.value) if done else None
        return CalibrationReport(folder=folder, n_complete=len(done),
                                 best_number=best.number if best else None,
                                 best_value=best.value if best else None,
                                 best_values={**dict(spec.fixed), **dict(best.params)} if best
                                 else {}, table=table, cpu_s=cpu_total, notes=notes)
    finally:
        unlock(fd)


def _core(text: str) -> str:
    """The spec without ``trials`` (raising the trial budget resumes the same calibration)."""
    return re.sub(r"(?m)^\s*trials\s*=.*$", "", text)


def _tell(storage, study, number: int, res: dict[str, Any]) -> None:
    """Store the trial's terms, outputs, folders, run ids and CPU time as user attributes, then
    its objective."""
    trial_id = storage.get_trial_id_from_study_id_trial_number(
        storage.get_study_id_from_name(study.study_name), number)
    for key, value in (("terms", res["terms"]), ("folders", res["folders"]),
                       ("cpu_s", res["cpu_s"]),
                       ("outputs", {k: v for k, v in res["outputs"].items()
                                    if k != "run_ids" and isinstance(v, (int, float))}),
                       ("run_ids", res["outputs"]["run_ids"])):
        storage.set_trial_user_attr(trial_id, key, json_safe(value))
    study.tell(number, res["value"])


def _n_complete(study) -> int:
    import optuna

    return sum(t.state == optuna.trial.TrialState.COMPLETE for t in study.trials)


def _rounded(values: dict[str, float]) -> dict[str, float]:
    return {k: float(f"{v:.4g}") for k, v in values.items()}


def _write_json(path: Path, data: dict) -> None:
    from drifteval.campaign.store import atomic_write_bytes

    atomic_write_bytes(path, json.dumps(data, indent=1, sort_keys=True).encode())


def trials_table(study):
    """Every trial: number, state, objective, values, terms, key outputs, CPU s, folders."""
    import pandas as pd

    rows = []
    for t in study.trials:
        row = {"trial": t.number, "state": t.state.name, "objective": t.value,
               "cpu_s": t.user_attrs.get("cpu_s")}
        row.update({f"p:{k}": v for k, v in t.params.items()})
        row.update({f"term:{k}": v for k, v in t.user_attrs.get("terms", {}).items()})
        outs = t.user_attrs.get("outputs", {})
        row.update({f"out:{target.name}": outs.get(target.name) for target in TARGETS})
        row["out:s3_mpc_left_off_road_m"] = outs.get("s3_mpc_left_off_road_m")
        row["out:s3_mpc_collided"] = outs.get("s3_mpc_collided")
        row["folders"] = json.dumps(t.user_attrs.get("folders", {}))
        rows.append(row)
    return pd.DataFrame.from_records(rows)


def write_trials_table(study, folder: Path):
    """``trials.parquet`` and ``trials.md`` in the calibration folder; the table."""
    from drifteval.campaign.store import atomic_write_bytes

    table = trials_table(study)
    import io

    buf = io.BytesIO()
    table.to_parquet(buf, index=False)
    atomic_write_bytes(folder / "trials.parquet", buf.getvalue())
    shown = table.drop(columns=["folders"])
    lines = ["| " + " | ".join(shown.columns) + " |", "|" + "---|" * len(shown.columns)]
    for r in shown.itertuples(index=False):
        lines.append("| " + " | ".join(f"{v:.4g}" if isinstance(v, float) else str(v)
                                       for v in r) + " |")
    atomic_write_bytes(folder / "trials.md", ("\n".join(lines) + "\n").encode())
    return table


def load_study(folder: str | Path):
    """The optuna study of a calibration folder (read only use)."""
    import optuna

    folder = Path(folder)
    meta = json.loads((folder / "calibration.json").read_text())
    return optuna.load_study(study_name=meta["name"], storage=_storage(folder))
