"""Runs in a worker: :func:`run_task` (a top-level function of a list of :class:`RunSpec`, one
pool task) and :func:`run_one` (a task of one run).

It builds each run's scenario and controller, runs them through
:func:`drifteval.sim.closed_loop.run_prepared` (device runs of one :func:`batch_key`, the ESC's,
as vmapped calls of :data:`~drifteval.sim.closed_loop.BATCH_LANES` padded lanes; host runs one by
one) and returns one :class:`RunResult` per run: the summary row (configuration, metrics,
status, provenance) and the down-sampled trace. A run's bits do not depend on the task it was
in. It never raises for a failing run: any exception becomes a row with status ``error`` and
the message, so the campaign goes on.

Worker set-up, once per process, on the first call with ``worker=True`` (the pool's workers):

- core pinning (docs/design.md, "XLA's threads on a small machine"): the
  worker claims a core by taking an exclusive ``flock`` on
  ``$TMPDIR/drifteval-cores-<uid>/core<k>.lock`` for the first free ``k`` of the process's
  allowed cores and pins itself there with ``os.sched_setaffinity``. The kernel drops the lock
  when the process dies, so a restarted worker finds its core free again, and two workers of one
  pool never share a core, whatever their pids. If every core is claimed (another campaign is
  running) the process is pinned by pid and the row says ``worker_core_shared``. The claim pins
  every thread of the process, XLA's pool thread included (one thread, :mod:`drifteval._jax`).
- ``PR_SET_PDEATHSIG`` (Linux): the worker dies with the process that started it, so a campaign
  killed with SIGKILL leaves no worker behind holding a core.

The parent of a ``--jobs 1`` pool runs :func:`run_task` itself (``worker=False``) and pins itself
with :func:`pin_to_free_core` / :func:`release_core` around the pool. Importing ``drifteval``
starts XLA's CPU client with a one-thread pool (:mod:`drifteval._jax`), before any claim; the
claim pins that thread with the others, and a release gives them all the mask saved at the claim.
"""

from __future__ import annotations

import json
import os
import re
import socket
import tempfile
import time
import traceback
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from drifteval._lock import try_lock, unlock
from drifteval.campaign.expand import RunSpec
from drifteval.scenario.road import PAPER_ROAD_NAME, road_columns
from drifteval.sim.status import RunStatus
from drifteval.vehicle.params import LC500, VehicleParams

# This process's core: the one it is pinned to, its lock file, whether it shares the core
# with another process, and the affinity it had before (the Dask workers report it too)
CORE: dict[str, Any] = {"core": None, "fd": None, "shared": False, "saved": None}
# What a run's code may raise and the run survives as an ``error`` row: a plugin's sys.exit()
# too, which would otherwise end an in-process (--jobs 1) campaign silently. Not Ctrl-C, nor
# the pool's own RunTimeout (both BaseExceptions, handled by the pool).
_RUN_FAILURES = (Exception, SystemExit)


@dataclass
class RunResult:
    run_id: str
    row: dict[str, Any]  # one summary row, the columns of drifteval.campaign.schema.run_schema
    trace: Any  # pandas.DataFrame or None (a run that raised before it started)


def core_lock_dir() -> Path:
    """``$DRIFTEVAL_CORE_LOCKS`` or ``$TMPDIR/drifteval-cores-<uid>``: one per machine, so two
    campaigns running at once do not pin their workers to the same cores."""
    default = Path(tempfile.gettempdir()) / f"drifteval-cores-{os.getuid()}"
    return Path(os.environ.get("DRIFTEVAL_CORE_LOCKS", default))


def pin_to_free_core() -> int | None:
    """Pin this process to a core no other drifteval worker holds (idempotent); the core."""
    if CORE["core"] is not None:
        return CORE["core"]
    try:
        cores = sorted(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # not Linux
        return None
    if len(cores) == 1:
        CORE["core"] = cores[0]
        return cores[0]
    CORE["saved"] = set(cores)
    lock_dir = core_lock_dir()
    lock_dir.mkdir(parents=True, exist_ok=True)
    for core in cores:
        fd = try_lock(lock_dir / f"core{core}.lock", mode=0o600)
        if fd is None:
            continue
        _pin_threads({core})
        CORE.update(core=core, fd=fd, shared=False)
        return core
    core = cores[os.getpid() % len(cores)]
    _pin_threads({core})
    CORE.update(core=core, fd=None, shared=True)
    return core


def _pin_threads(cores: set[int]) -> None:
    """Every thread of this process on ``cores`` (threads started later inherit the caller's).
    Raises if the calling thread cannot be pinned, as a claim must not report a core it lacks."""
    from drifteval._jax import set_affinity, thread_ids

    os.sched_setaffinity(0, cores)
    for tid in thread_ids():
        set_affinity(tid, cores)


def release_core() -> None:
    """Undo :func:`pin_to_free_core` (for a parent process that ran runs itself)."""
    if CORE["fd"] is not None:
        unlock(CORE["fd"])
    if CORE["saved"]:
        _pin_threads(CORE["saved"])
    CORE.update(core=None, fd=None, shared=False, saved=None)


def die_with_parent() -> None:
    """Ask the kernel to SIGKILL this process when its parent dies (Linux; no-op elsewhere)."""
    import ctypes
    import signal

    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, int(signal.SIGKILL), 0, 0, 0)  # PR_SET_PDEATHSIG = 1
    except (OSError, AttributeError):
        return
    if os.getppid() == 1:  # the parent died before the call: nobody will signal us
        os._exit(1)


def run_one(spec: RunSpec, worker: bool = False) -> RunResult:
    """Simulate one run; never raises for a failing run (status ``error`` with the message).
    :func:`run_task` of this run alone: a device run is one padded lane group of
    :func:`drifteval.sim.closed_loop.run_batch`, so it gets the bits it gets in any batch.

    ``worker=True`` (a pool worker): on the first call, pin the process to a free core and tie
    its life to its parent's (module docstring)."""
    return run_task([spec], worker=worker)[0]


_PREPARED = False


def prepare_process() -> None:
    """Import what a run needs and load JAX's lowering machinery, once per process, before a
    time limit is armed: a limit that interrupts an import half-way leaves the process unable to
    run anything after it (JAX registers its MLIR dialects once per process, and the import
    retried raises "Dialect namespace 'mhlo' is already registered"). A failure here is left to
    the task, which reports it as its runs' ``error``."""
    global _PREPARED
    if _PREPARED:
        return
    try:
        import drifteval.sim.closed_loop  # noqa: F401 - the simulator and its controllers
        from drifteval._jax import configure_jax

        configure_jax()
        import jax

        jax.jit(lambda x: x + 1.0).lower(0.0)  # lowering imports the dialects, no compile
    except _RUN_FAILURES:
        return
    _PREPARED = True


def run_task(specs: list[RunSpec], worker: bool = False) -> list[RunResult]:
    """Simulate ``specs`` (one pool task: a batch of runs of one :func:`batch_key`, or one run)
    through :func:`drifteval.sim.closed_loop.run_prepared`, so device runs share vmapped calls;
    one :class:`RunResult` per spec, in order. Never raises for a failing run: a run that cannot
    be built is an ``error`` row of its own; an exception of the batched call makes every run
    of the call an ``error`` row. ``started_at``: the task's start.

    Costs: ``wall_time_s`` is the run's share of the call that simulated it (an equal share of
    a batch's, :func:`drifteval.sim.closed_loop.run_prepared`) plus an equal share of the rest
    of the task's wall time (building the controllers, the bookkeeping), so the rows of a task
    add up to its wall time; ``batch_size`` and ``batch_id`` say which runs shared the call
    (:func:`batch_columns`)."""
    started_at = datetime.now(timezone.utc)
    wall0 = time.perf_counter()
    if worker and CORE["core"] is None:
        die_with_parent()
    core = pin_to_free_core() if worker else CORE["core"]
    rows = [config_columns(spec) for spec in specs]
    traces: list[Any] = [None] * len(specs)
    simulated: dict[int, float] = {}  # each simulated run's share of its call's wall time
    batches: dict[int, list[int]] = {}  # each run's call: the positions in specs of its runs
    try:
        import drifteval
        from drifteval.sim.closed_loop import prepare, run_prepared
        from drifteval.sim.metrics import SPIN_LIMIT_DEG, spin_margin

        by_trace: dict[int, list[int]] = {}  # one trace_every per batched call
        prepared: dict[int, Any] = {}
        for i, spec in enumerate(specs):
            rows[i]["drifteval_version"] = drifteval.__version__
            try:
                prepared[i] = prepare(spec.scenario, spec.controller, trace_every=spec.trace_every,
                                      **spec.controller_options)
                by_trace.setdefault(spec.trace_every, []).append(i)
            except _RUN_FAILURES as exc:
                _error(rows[i], exc)
        for trace_every, members in by_trace.items():
            try:
                outcomes = run_prepared([prepared[i] for i in members], trace_every=trace_every)
            except _RUN_FAILURES as exc:
                for i in members:
                    _error(rows[i], exc)
                    batches[i] = members  # the runs of the call that failed
                continue
            for i, outcome in zip(members, outcomes):
                row = rows[i]
                row.update(outcome.metrics)
                if specs[i].spin_limit_deg != SPIN_LIMIT_DEG:  # [failure] spin_limit_deg
                    row["margin_spun_deg"] = spin_margin(row["max_abs_beta_deg"],
                                                         specs[i].spin_limit_deg)
                row["status"] = str(outcome.status)  # the plain string, as stored
                row["message"] = outcome.message
                row["error"] = None if outcome.status == RunStatus.OK else outcome.message
                traces[i] = outcome.trace
                simulated[i] = outcome.metrics["wall_time_s"]
                batches[i] = [members[j] for j in outcome.batch]
    except _RUN_FAILURES as exc:
        for row in rows:
            if "status" not in row:
                _error(row, exc)
    wall = time.perf_counter() - wall0
    rest = max(0.0, wall - sum(simulated.values())) / max(1, len(specs))
    for i, row in enumerate(rows):
        row["host"] = socket.gethostname()
        row["worker_pid"] = os.getpid()
        row["worker_core"] = core
        row["worker_core_shared"] = bool(CORE["shared"]) if core is not None else None
        row["started_at"] = started_at
        row["wall_time_s"] = simulated.get(i, 0.0) + rest
        row.update(batch_columns([specs[j] for j in batches.get(i, [i])]))
    return [RunResult(run_id=spec.run_id, row=row, trace=trace)
            for spec, row, trace in zip(specs, rows, traces)]


def batch_columns(batch: list[RunSpec]) -> dict[str, Any]:
    """The row columns of each run of ``batch``, the runs simulated in one call (one run: a run
    simulated alone): ``batch_size``, their number, and ``batch_id``, the first one's run id
    (shared by the batch's rows, and the same for the same grouping of the same runs)."""
    return {"batch_size": len(batch), "batch_id": batch[0].run_id}


def batch_key(spec: RunSpec) -> tuple | None:
    """The key of the runs a pool may hand to one worker as one :func:`run_task` (device runs
    that :func:`drifteval.sim.closed_loop.run_prepared` simulates as one call: same controller,
    trace sampling, shape and speed, so the batch's lanes end together), or None for a run that
    goes alone (a host controller such as the MPC, or a run that cannot be built: its worker
    reports why). Builds the controller here, without starting JAX's backend.

    Memoised on everything of the run but its ice patches (:func:`_key_signature`): in a
    campaign the patches are what changes from run to run, and they never change the key (a
    vmapped call takes every friction map). The key is only a grouping hint: ``run_prepared``
    groups a task's runs by their own keys again, so a run grouped wrongly would still be
    simulated correctly, only in a call of its own."""
    signature = _key_signature(spec)
    if signature not in _KEYS:
        if len(_KEYS) > 4096:  # e.g. a car drawn per ice set: bound the memory
            _KEYS.clear()
        _KEYS[signature] = _batch_key(spec)
    return _KEYS[signature]


_KEYS: dict[tuple, tuple | None] = {}


def _key_signature(spec: RunSpec) -> tuple:
    scenario = json.loads(spec.scenario_json)
    scenario.pop("friction", None)
    return (spec.controller, spec.controller_options_json, spec.trace_every, spec.v_ref_mps,
            json.dumps(scenario, sort_keys=True))


def _batch_key(spec: RunSpec) -> tuple | None:
    try:
        from drifteval.sim.closed_loop import batch_key as device_key, prepare

        scenario, ctrl = prepare(spec.scenario, spec.controller, trace_every=spec.trace_every,
                                 **spec.controller_options)
        key = device_key(scenario, ctrl)
    except Exception:  # noqa: BLE001 - the run's own task will report it
        return None
    return None if key is None else (spec.controller, spec.trace_every, spec.v_ref_mps, key)


def _error(row: dict[str, Any], exc: BaseException) -> None:
    row["status"] = RunStatus.ERROR.value
    row["error"] = row["message"] = _describe(exc)


def config_columns(spec: RunSpec) -> dict[str, Any]:
    """The configuration part of a row: ids, arm and controller, grid point, the drawn patches,
    the snow friction, the car (its preset, a short hash of every field, and the value of each
    field the campaign sets), the car the controller believes in (each field some arm believes
    otherwise) and, in S3, the oncoming car's parameters."""
    scenario = json.loads(spec.scenario_json)
    row: dict[str, Any] = {
        "run_id": spec.run_id, "campaign": spec.campaign, "scenario": scenario["kind"],
        "arm": spec.arm_name, "controller": spec.controller, "v_ref_mps": spec.v_ref_mps,
        "ice_set": spec.ice_set, "seed": spec.seed,
    }
    for j, p in enumerate(scenario["friction"]["patches"]):
        row[f"patch{j}_axle"] = p["axle"]
        row[f"patch{j}_start_m"] = p["start_m"]
        row[f"patch{j}_length_m"] = p["length_m"]
        row[f"patch{j}_mu"] = p["mu"]
        if "side" in p:  # a patch with a lateral extent (split-mu): only then, as the loop's
            row[f"patch{j}_side"] = p["side"]
        if "e_m" in p:
            row[f"patch{j}_e_from_m"], row[f"patch{j}_e_to_m"] = map(float, p["e_m"])
    row["base_mu"] = float(scenario["friction"]["base_mu"])
    road = road_columns(scenario["road"])
    if road["road_name"] != PAPER_ROAD_NAME:  # the paper's rows stay as they were
        row.update(road)
    car = VehicleParams.from_dict(scenario["vehicle"]) if "vehicle" in scenario else LC500
    row["vehicle_preset"] = spec.vehicle_preset
    row["vehicle_hash"] = car.hash()
    for name in spec.vehicle_fields:
        row[f"vehicle_{name}"] = float(getattr(car, name))
    if spec.belief_fields:  # what the controller was built with (the true car where no belief)
        believed = VehicleParams.from_dict(scenario["belief"]) if "belief" in scenario else car
        for name in spec.belief_fields:
            row[f"belief_{name}"] = float(getattr(believed, name))
    for key, value in (scenario.get("other") or {}).items():  # S3: the oncoming car
        row[f"other_{key}"] = value
    row.update(loop_columns(scenario.get("loop")))
    if spec.design_json:  # a set's given values (a design point...): its parameters as columns
        for name, value in json.loads(spec.design_json).items():
            row[design_column(name)] = value
    if spec.sample_json:  # an estimate's draw: what its weight needs
        row.update(json.loads(spec.sample_json))
    return row


def loop_columns(loop: dict[str, Any] | None) -> dict[str, Any]:
    """The row columns of a run's loop (none for the ideal loop of a spec without [loop]):
    ``loop_latency_s``, ``loop_jitter_s`` (the distribution as JSON, "" for none),
    ``loop_seed``, and ``loop_noise_<channel>`` / ``loop_bias_<channel>`` for each channel the
    campaign sets (in the channel's unit, as in the spec)."""
    if loop is None:
        return {}
    cols: dict[str, Any] = {"loop_latency_s": float(loop["latency_s"]),
                            "loop_jitter_s": "" if loop.get("jitter") is None
                            else json.dumps(loop["jitter"], sort_keys=True),
                            "loop_seed": int(loop.get("seed", 0))}
    for what in ("noise", "bias"):
        for name, value in sorted((loop.get(what) or {}).items()):
            cols[f"loop_{what}_{name}"] = float(value)
    return cols


def design_column(parameter: str) -> str:
    """Row column of a [sensitivity] parameter: ``vehicle.C_r`` -> ``design_vehicle_C_r``,
    ``ice.patches[1].length_m`` -> ``design_ice_patches_1_length_m``."""
    return "design_" + re.sub(r"_+", "_", re.sub(r"[^A-Za-z0-9_]", "_", parameter)).strip("_")


def _describe(exc: BaseException) -> str:
    frames = traceback.extract_tb(exc.__traceback__)
    where = f" (at {Path(frames[-1].filename).name}:{frames[-1].lineno} in {frames[-1].name})"
    return f"{type(exc).__name__}: {exc}{where if frames else ''}"
