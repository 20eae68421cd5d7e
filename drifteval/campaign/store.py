"""The results folder of one campaign, ``DIR/<campaign name>/``, written by the parent only.

::

    manifest.json            the spec as given and normalised, its hash, versions, dates
    runs/<run_id>.parquet    one summary row per finished run (schema: run_schema)
    traces/<run_id>.parquet  the run's down-sampled trace (drifteval.sim.closed_loop.write_trace)
    tables/summary.{parquet,md,csv}
    lock                     pid, host and start time of the process using the folder

Every file is written to a hidden temporary name in its folder, flushed, fsynced and renamed
(``os.replace``): a run is done exactly when ``runs/<run_id>.parquet`` exists, and its trace is
written before it. The lock is an ``flock`` on ``lock``: a second launch is refused with the
holder's pid, host and start time; the kernel drops the lock of a killed process, so its file is
recognised as stale (``os.kill(pid, 0)`` says whether the pid still runs) and taken over.
"""

from __future__ import annotations

import json
import os
import re
import socket
import subprocess
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from drifteval.sim.metrics import METRIC_COLUMNS

MANIFEST_FORMAT = 1
RUN_SPEC_META_KEY = b"drifteval.run_spec"
RUN_ID_RE = re.compile(r"^[0-9a-f]{16}$")

_CONFIG = [
    ("run_id", pa.string()), ("campaign", pa.string()), ("scenario", pa.string()),
    ("controller", pa.string()), ("v_ref_mps", pa.float64()), ("ice_set", pa.int64()),
    ("seed", pa.int64()),
]  # fmt: skip
_BOOL_METRICS = {"departed", "aborted", "collided"}
_STATUS = [("status", pa.string()), ("error", pa.string()), ("message", pa.string())]
_PROVENANCE = [
    ("drifteval_version", pa.string()), ("spec_hash", pa.string()), ("git_commit", pa.string()),
    ("source_hash", pa.string()),
    ("host", pa.string()), ("worker_pid", pa.int64()), ("worker_core", pa.int64()),
    ("worker_core_shared", pa.bool_()), ("started_at", pa.timestamp("us", tz="UTC")),
    ("wall_time_s", pa.float64()),
]  # fmt: skip


def metric_fields() -> list[tuple[str, pa.DataType]]:
    """The metric columns of ``drifteval simulate`` (status and wall time are placed apart)."""
    return [(name, pa.bool_() if name in _BOOL_METRICS else pa.float64())
            for name in METRIC_COLUMNS if name not in ("status", "wall_time_s")]  # fmt: skip


def run_schema(n_patches: int, extra: dict[str, Any] | None = None) -> pa.Schema:
    """Schema of a run row: configuration, ``patch<j>_{axle,start_m,length_m,mu}``, metrics,
    status, provenance, then the controller's own summary keys (``extra``, sorted by name)."""
    fields = list(_CONFIG)
    for j in range(n_patches):
        fields += [(f"patch{j}_axle", pa.string()), (f"patch{j}_start_m", pa.float64()),
                   (f"patch{j}_length_m", pa.float64()), (f"patch{j}_mu", pa.float64())]
    fields += metric_fields() + _STATUS + _PROVENANCE
    known = {name for name, _ in fields}
    for name in sorted(extra or {}):
        if name not in known:
            fields.append((name, _extra_type(extra[name])))
    return pa.schema(fields)


def _extra_type(value: Any) -> pa.DataType:
    if isinstance(value, bool):
        return pa.bool_()
    if isinstance(value, (int, float)):
        return pa.float64()
    return pa.string()


class LockError(RuntimeError):
    """The folder is in use by another live process."""


class CampaignStore:
    """Paths and atomic reads / writes of one campaign folder."""

    def __init__(self, folder: str | Path) -> None:
        self.folder = Path(folder)
        self.manifest_path = self.folder / "manifest.json"
        self.runs_dir = self.folder / "runs"
        self.traces_dir = self.folder / "traces"
        self.tables_dir = self.folder / "tables"
        self.lock_path = self.folder / "lock"
        self._lock_fd: int | None = None

    # -- manifest ------------------------------------------------------------------------------

    def exists(self) -> bool:
        return self.manifest_path.is_file()

    def read_manifest(self) -> dict[str, Any]:
        return json.loads(self.manifest_path.read_text(encoding="utf-8"))

    def write_manifest(self, manifest: dict[str, Any]) -> None:
        atomic_write_bytes(self.manifest_path,
                           (json.dumps(manifest, indent=2, sort_keys=False) + "\n").encode())

    # -- runs ----------------------------------------------------------------------------------

    def done_ids(self) -> set[str]:
        """Ids with a run file; temporary files (hidden, ``.tmp``) never count."""
        if not self.runs_dir.is_dir():
            return set()
        return {p.stem for p in self.runs_dir.glob("*.parquet")
                if not p.name.startswith(".") and RUN_ID_RE.match(p.stem)}  # fmt: skip

    def run_path(self, run_id: str) -> Path:
        return self.runs_dir / f"{run_id}.parquet"

    def trace_path(self, run_id: str) -> Path:
        return self.traces_dir / f"{run_id}.parquet"

    def write_result(self, result, run_spec, *, spec_hash: str, git_commit: str | None,
                     source_hash: str | None = None) -> None:  # fmt: skip
        """Trace first, then the row: the run is done when the row's file appears."""
        row = dict(result.row)
        row["spec_hash"] = spec_hash
        row["git_commit"] = git_commit
        row["source_hash"] = source_hash
        if result.trace is not None:
            from drifteval.sim.closed_loop import write_trace

            write_trace(self.trace_path(result.run_id), result.trace, run_spec.scenario,
                        metrics=_jsonable_row(row), controller=run_spec.controller)  # fmt: skip
        elif self.trace_path(result.run_id).exists():  # a retried run that now failed early
            self.trace_path(result.run_id).unlink()
        n_patches = len(run_spec.patches)
        base = {name for name in run_schema(n_patches).names}
        schema = run_schema(n_patches, {k: v for k, v in row.items() if k not in base})
        table = pa.Table.from_pylist([{name: row.get(name) for name in schema.names}],
                                     schema=schema)  # fmt: skip
        meta = {RUN_SPEC_META_KEY: json.dumps(run_spec.to_dict(), sort_keys=True).encode()}
        table = table.replace_schema_metadata(meta)
        atomic_write_parquet(self.run_path(result.run_id), table)

    def read_rows(self, run_ids: set[str] | None = None) -> pa.Table:
        """All run rows as one table (columns of every file; missing ones null)."""
        ids = sorted(self.done_ids() if run_ids is None else run_ids & self.done_ids())
        # one-row files: the plain reader without threads is ~4x faster than pq.read_table
        tables = [pq.ParquetFile(self.run_path(i)).read(use_threads=False) for i in ids]
        if not tables:
            return run_schema(0).empty_table()
        tables = [t.replace_schema_metadata(None) for t in tables]
        return pa.concat_tables(tables, promote_options="permissive")

    def clean_tmp(self) -> int:
        """Remove temporary files left by a killed writer (call with the lock held)."""
        n = 0
        for folder in (self.folder, self.runs_dir, self.traces_dir, self.tables_dir):
            if folder.is_dir():
                for p in folder.glob(".*.tmp"):
                    p.unlink(missing_ok=True)
                    n += 1
        return n

    # -- lock ----------------------------------------------------------------------------------

    def acquire_lock(self) -> str | None:
        """Take the folder's lock; a note if a stale one was taken over. :class:`LockError` if a
        live process holds it."""
        import fcntl

        self.folder.mkdir(parents=True, exist_ok=True)
        while True:
            fd = os.open(self.lock_path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                holder = _read_lock(fd)
                os.close(fd)
                raise LockError(f"{self.folder} is in use by {_describe_holder(holder)}; wait "
                                f"for it to finish or stop it first") from None  # fmt: skip
            # the file may have been removed and re-created by its previous holder meanwhile
            try:
                same = os.stat(self.lock_path).st_ino == os.fstat(fd).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)
        previous = _read_lock(fd)
        note = None
        if previous:
            alive = _pid_alive(previous.get("pid")) and previous.get("host") == socket.gethostname()
            state = "still running but not holding it" if alive else "no longer running"
            note = f"took over a stale lock of {_describe_holder(previous)} ({state})"
        info = {"pid": os.getpid(), "host": socket.gethostname(), "started_at": _now()}
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(info).encode(), 0)
        os.fsync(fd)
        self._lock_fd = fd
        return note

    def release_lock(self) -> None:
        import fcntl

        if self._lock_fd is None:
            return
        try:
            os.unlink(self.lock_path)  # while still holding it: nobody can take it in between
        except FileNotFoundError:
            pass
        fcntl.flock(self._lock_fd, fcntl.LOCK_UN)
        os.close(self._lock_fd)
        self._lock_fd = None

    def lock_holder(self) -> dict[str, Any] | None:
        """Who holds the lock now (None if nobody)."""
        import fcntl

        if not self.lock_path.exists():
            return None
        try:
            fd = os.open(self.lock_path, os.O_RDONLY)
        except FileNotFoundError:
            return None
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
            except OSError:
                return _read_lock(fd) or {"pid": None, "host": None}
            fcntl.flock(fd, fcntl.LOCK_UN)
            return None
        finally:
            os.close(fd)


# -- helpers ---------------------------------------------------------------------------------------


def atomic_write_bytes(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def atomic_write_parquet(path: Path, table: pa.Table) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "wb") as f:
        pq.write_table(table, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def git_commit() -> str | None:
    """``HEAD`` of the checkout drifteval runs from, ``+dirty`` if it has local changes."""
    here = Path(__file__).resolve().parent
    try:
        head = subprocess.run(["git", "-C", str(here), "rev-parse", "HEAD"], capture_output=True,
                              text=True, timeout=5, check=True).stdout.strip()  # fmt: skip
        dirty = subprocess.run(["git", "-C", str(here), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=5).stdout.strip()  # fmt: skip
    except (OSError, subprocess.SubprocessError):
        return None
    return head + ("+dirty" if dirty else "") if head else None


def source_hash() -> str:
    """First 16 hex of the SHA-256 of drifteval's Python sources (paths and contents): tells
    apart runs made from different working trees of the same (dirty) commit."""
    import hashlib

    root = Path(__file__).resolve().parent.parent
    digest = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        digest.update(str(path.relative_to(root)).encode() + b"\0" + path.read_bytes() + b"\0")
    return digest.hexdigest()[:16]


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


def _read_lock(fd: int) -> dict[str, Any]:
    try:
        data = os.pread(fd, 4096, 0)
        return json.loads(data) if data.strip() else {}
    except (OSError, ValueError):
        return {}


def _pid_alive(pid: Any) -> bool:
    if not isinstance(pid, int) or pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _describe_holder(holder: dict[str, Any]) -> str:
    if not holder or holder.get("pid") is None:
        return "another process"
    return (f"pid {holder.get('pid')} on {holder.get('host', '?')} since "
            f"{holder.get('started_at', '?')}")  # fmt: skip


def _jsonable_row(row: dict[str, Any]) -> dict[str, Any]:
    out = {}
    for key, value in row.items():
        if isinstance(value, datetime):
            value = value.isoformat()
        out[key] = value
    return out
