"""One run in a worker: :func:`run_one` (a top-level function of one :class:`RunSpec`).

It builds the scenario, runs :func:`drifteval.sim.closed_loop.run` and returns a
:class:`RunResult`: the summary row (configuration, metrics, status, provenance) and the
down-sampled trace. It never raises for a failing run: any exception becomes a row with status
``error`` and the message, so the campaign goes on.

Worker set-up, once per process, on the first call with ``worker=True`` (the pool's workers):

- core pinning (design.md: on 2 cores XLA's thread pool otherwise doubles the JAX time): the
  worker claims a core by taking an exclusive ``flock`` on
  ``$TMPDIR/drifteval-cores-<uid>/core<k>.lock`` for the first free ``k`` of the process's
  allowed cores and pins itself there with ``os.sched_setaffinity``. The kernel drops the lock
  when the process dies, so a restarted worker finds its core free again, and two workers of one
  pool never share a core, whatever their pids. If every core is claimed (another campaign is
  running) the process is pinned by pid and the row says ``worker_core_shared``. The claim
  happens before the first JAX computation, so XLA sizes its thread pool for one core.
- ``PR_SET_PDEATHSIG`` (Linux): the worker dies with the process that started it, so a campaign
  killed with SIGKILL leaves no worker behind holding a core.

The parent of a ``--jobs 1`` pool runs :func:`run_one` itself (``worker=False``) and pins itself
with :func:`pin_to_free_core` / :func:`release_core` around the pool. The models and controllers
are imported inside :func:`run_one`, after pinning: importing ``drifteval`` configures JAX but
does not start XLA, whose CPU backend (and its thread pool) comes up at the first computation.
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

from drifteval.campaign.expand import RunSpec
from drifteval.vehicle.params import LC500, VehicleParams

_CORE: dict[str, Any] = {"core": None, "fd": None, "shared": False, "saved": None}


@dataclass
class RunResult:
    run_id: str
    row: dict[str, Any]  # one summary row, the columns of drifteval.campaign.store.run_schema
    trace: Any  # pandas.DataFrame or None (a run that raised before it started)


def core_lock_dir() -> Path:
    """``$DRIFTEVAL_CORE_LOCKS`` or ``$TMPDIR/drifteval-cores-<uid>``: one per machine, so two
    campaigns running at once do not pin their workers to the same cores."""
    default = Path(tempfile.gettempdir()) / f"drifteval-cores-{os.getuid()}"
    return Path(os.environ.get("DRIFTEVAL_CORE_LOCKS", default))


def pin_to_free_core() -> int | None:
    """Pin this process to a core no other drifteval worker holds (idempotent); the core."""
    import fcntl

    if _CORE["core"] is not None:
        return _CORE["core"]
    try:
        cores = sorted(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # not Linux
        return None
    if len(cores) == 1:
        _CORE["core"] = cores[0]
        return cores[0]
    _CORE["saved"] = set(cores)
    lock_dir = core_lock_dir()
    lock_dir.mkdir(parents=True, exist_ok=True)
    for core in cores:
        fd = os.open(lock_dir / f"core{core}.lock", os.O_RDWR | os.O_CREAT, 0o600)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            continue
        os.sched_setaffinity(0, {core})
        _CORE.update(core=core, fd=fd, shared=False)
        return core
    core = cores[os.getpid() % len(cores)]
    os.sched_setaffinity(0, {core})
    _CORE.update(core=core, fd=None, shared=True)
    return core


def release_core() -> None:
    """Undo :func:`pin_to_free_core` (for a parent process that ran runs itself)."""
    import fcntl

    if _CORE["fd"] is not None:
        fcntl.flock(_CORE["fd"], fcntl.LOCK_UN)
        os.close(_CORE["fd"])
    if _CORE["saved"]:
        os.sched_setaffinity(0, _CORE["saved"])
    _CORE.update(core=None, fd=None, shared=False, saved=None)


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

    ``worker=True`` (a pool worker): on the first call, pin the process to a free core and tie
    its life to its parent's (module docstring)."""
    started_at = datetime.now(timezone.utc)
    wall0 = time.perf_counter()
    if worker and _CORE["core"] is None:
        die_with_parent()
    core = pin_to_free_core() if worker else _CORE["core"]
    row = config_columns(spec)
    trace = None
    try:
        import drifteval
        from drifteval.sim.closed_loop import run

        row["drifteval_version"] = drifteval.__version__
        outcome = run(spec.scenario, spec.controller, trace_every=spec.trace_every,
                      **spec.controller_options)  # fmt: skip
        row.update(outcome.metrics)
        row["status"] = outcome.status
        row["message"] = outcome.message
        row["error"] = None if outcome.status == "ok" else outcome.message
        trace = outcome.trace
    except Exception as exc:  # noqa: BLE001 - a failing run is a result, not a crash
        row["status"] = "error"
        row["error"] = row["message"] = _describe(exc)
    row["host"] = socket.gethostname()
    row["worker_pid"] = os.getpid()
    row["worker_core"] = core
    row["worker_core_shared"] = bool(_CORE["shared"]) if core is not None else None
    row["started_at"] = started_at
    row["wall_time_s"] = time.perf_counter() - wall0
    return RunResult(run_id=spec.run_id, row=row, trace=trace)


def config_columns(spec: RunSpec) -> dict[str, Any]:
    """The configuration part of a row: ids, arm and controller, grid point, the drawn patches,
    the snow friction, the car (its preset, a short hash of every field, and the value of each
    field the campaign sets) and, in S3, the oncoming car's parameters."""
    scenario = json.loads(spec.scenario_json)
    row: dict[str, Any] = {
        "run_id": spec.run_id, "campaign": spec.campaign, "scenario": scenario["kind"],
        "arm": spec.arm_name, "controller": spec.controller, "v_ref_mps": spec.v_ref_mps,
        "ice_set": spec.ice_set, "seed": spec.seed,
    }  # fmt: skip
    for j, p in enumerate(scenario["friction"]["patches"]):
        row[f"patch{j}_axle"] = p["axle"]
        row[f"patch{j}_start_m"] = p["start_m"]
        row[f"patch{j}_length_m"] = p["length_m"]
        row[f"patch{j}_mu"] = p["mu"]
    row["base_mu"] = float(scenario["friction"]["base_mu"])
    car = VehicleParams.from_dict(scenario["vehicle"]) if "vehicle" in scenario else LC500
    row["vehicle_preset"] = spec.vehicle_preset
    row["vehicle_hash"] = car.hash()
    for name in spec.vehicle_fields:
        row[f"vehicle_{name}"] = float(getattr(car, name))
    for key, value in (scenario.get("other") or {}).items():  # S3: the oncoming car
        row[f"other_{key}"] = value
    if spec.design_json:  # a [sensitivity] design point: its parameters as columns
        for name, value in json.loads(spec.design_json).items():
            row[design_column(name)] = value
    return row


def design_column(parameter: str) -> str:
    """Row column of a [sensitivity] parameter: ``vehicle.C_r`` -> ``design_vehicle_C_r``,
    ``ice.patches[1].length_m`` -> ``design_ice_patches_1_length_m``."""
    return "design_" + re.sub(r"_+", "_", re.sub(r"[^A-Za-z0-9_]", "_", parameter)).strip("_")


def _describe(exc: BaseException) -> str:
    frames = traceback.extract_tb(exc.__traceback__)
    where = f" (at {Path(frames[-1].filename).name}:{frames[-1].lineno} in {frames[-1].name})"
    return f"{type(exc).__name__}: {exc}{where if frames else ''}"
