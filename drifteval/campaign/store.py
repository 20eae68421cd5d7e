"""The results folder of one campaign, ``DIR/<campaign name>/``, written by the parent only.

::

    manifest.json              the spec as given and normalised, its hash, provenance, dates
    runs/<run_id>.parquet      one summary row per run finished since the last compaction
    runs/parts/part-<n>.parquet  compacted rows: many finished runs per file (sorted by run_id)
    traces/<run_id>.parquet    the run's down-sampled trace (drifteval.sim.closed_loop.write_trace)
    tables/summary.{parquet,md,csv}
    expected.parquet           the spec's run ids and grid points (a cache; rebuilt from the spec)
    quarantine/                damaged files set aside (they count as not done; a trace as
                               trace-<run_id>.parquet, and its run runs again)
    lock                       pid, host and start time of the process using the folder

Every file is written to a hidden temporary name in its folder, flushed, fsynced, renamed
(``os.replace``) and its folder fsynced: a run is done exactly when ``runs/<run_id>.parquet``
exists or a part holds its row, and its trace is written before it. A failed write (a full disk)
removes its temporary file and raises :class:`StoreError`: what was stored stays as it was.

Compaction (:meth:`CampaignStore.compact`, with the lock held) writes the loose run files into a
new part, makes it durable, and only then removes them; a killed compaction leaves rows that are
both loose and in a part, which is harmless: a row's live copy is the loose file if there is one,
else the one in the part with the highest number (a rerun with ``--retry-failed`` writes a loose
file that shadows the part's row until the next compaction). Parts are merged when there are more
than :data:`MAX_PARTS`. Readers never need the lock.

A run file that does not read, or lacks the required columns, or whose ``run_id`` is not its
name, or that does not fit the campaign's columns (a column whose type differs from the one the
harness or the first stored row gave it), is damaged: readers skip it (it counts as not done) and
the next launch moves it to ``quarantine/`` (:meth:`CampaignStore.scan`), so it is run again. A
row that would not fit is never written: the run is stored as ``error`` without the column,
saying why. A trace file that is not framed as Parquet, or whose footer names another run than
its name (:func:`~drifteval.sim.trace_io.trace_run_id`: its ``drifteval.run_id`` key, or in an
older trace the row it stores), is skipped by ``query`` and set aside by the next launch, which
reruns its run. The row schema
(:class:`~drifteval.campaign.schema.CampaignSchema`, :func:`~drifteval.campaign.schema.run_schema`)
and the checks of one file are :mod:`drifteval.campaign.schema`'s; the names callers use import
from here too.

The lock is an ``flock`` on ``lock``: a second launch is refused with the holder's pid, host and
start time; the kernel drops the lock of a killed process, so its file is recognised as stale
(``os.kill(pid, 0)`` says whether the pid still runs) and taken over.
"""

from __future__ import annotations

import json
import os
import re
import socket
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Iterable

import pyarrow as pa
import pyarrow.parquet as pq

from drifteval._io import atomic_write, fsync_dir
from drifteval._lock import lock_fd, unlock
from drifteval.campaign.schema import (CampaignSchema, check_part_file, check_run_file,
                                       concat_rows, error_reason, live_rows, load_run_file,
                                       read_loose_file, read_parquet_columns, read_part,
                                       read_part_ids, refused_row, run_row_table, run_schema)
# the row schema's names that callers import from the store
from drifteval.campaign.schema import REQUIRED_COLUMNS, fixed_type, metric_fields  # noqa: F401
from drifteval.sim.status import RunStatus

MANIFEST_FORMAT = 1
RUN_SPEC_META_KEY = b"drifteval.run_spec"
EXPECTED_META_KEY = b"drifteval.expected"
RUN_ID_RE = re.compile(r"[0-9a-f]{16}")
PART_RE = re.compile(r"part-([0-9]{8})\.parquet")
# Compact once this many loose run files have piled up (a launch compacts at its start and end):
# a small campaign keeps one file per run, which is easy to look at; 10^5 files are not.
# ``DRIFTEVAL_COMPACT_MIN_FILES`` overrides it (tests use 1).
COMPACT_MIN_FILES = 256
MAX_PARTS = 8
TRACE_PREFIX = "trace-"  # a trace set aside: quarantine/trace-<run_id>.parquet
# Statuses a run can end with besides the closed loop's own (ok, diverged, solver_failed, error).
WORKER_DIED, TIMEOUT = RunStatus.WORKER_DIED, RunStatus.TIMEOUT


class StoreError(RuntimeError):
    """The folder cannot be read or written (damaged manifest, full disk, not a writable
    folder); one line, and nothing stored was changed."""


@dataclass
class Scan:
    """The run files of a folder: ``loose`` readable run files, ``damaged`` (path, reason)
    pairs, ``parts`` in ascending order, ``quarantined`` files set aside so far."""

    loose: list[Path] = field(default_factory=list)
    damaged: list[tuple[Path, str]] = field(default_factory=list)
    parts: list[Path] = field(default_factory=list)
    quarantined: int = 0
    schema: "CampaignSchema" = field(default_factory=CampaignSchema)  # of the good files


class LockError(RuntimeError):
    """The folder is in use by another live process."""


class CampaignStore:
    """Paths and atomic reads / writes of one campaign folder."""

    def __init__(self, folder: str | Path) -> None:
        self.folder = Path(folder)
        self.manifest_path = self.folder / "manifest.json"
        self.runs_dir = self.folder / "runs"
        self.parts_dir = self.runs_dir / "parts"
        self.traces_dir = self.folder / "traces"
        self.tables_dir = self.folder / "tables"
        self.quarantine_dir = self.folder / "quarantine"
        self.expected_path = self.folder / "expected.parquet"
        self.lock_path = self.folder / "lock"
        self._lock_fd: int | None = None
        self._schema: CampaignSchema | None = None  # the writer's, from its last scan

    # -- manifest ------------------------------------------------------------------------------

    def exists(self) -> bool:
        return self.manifest_path.is_file()

    def read_manifest(self) -> dict[str, Any]:
        """The manifest; :class:`StoreError` if it does not read as a JSON object."""
        try:
            manifest = json.loads(self.manifest_path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, ValueError) as err:
            raise StoreError(f"{self.manifest_path} is damaged ({error_reason(err)}); nothing was "
                             f"changed: restore it, or move the folder away to start "
                             f"afresh") from None
        if not isinstance(manifest, dict) or not isinstance(manifest.get("spec"), dict):
            raise StoreError(f"{self.manifest_path} is damaged (not a drifteval manifest); "
                             f"nothing was changed: restore it, or move the folder away to "
                             f"start afresh")
        for key in ("history", "provenance_history"):
            if not isinstance(manifest.get(key, []), list):
                raise StoreError(f"{self.manifest_path} is damaged ({key!r} is "
                                 f"{type(manifest[key]).__name__}, not a list); nothing was "
                                 f"changed: restore it, or move the folder away to start "
                                 f"afresh")
        return manifest

    def write_manifest(self, manifest: dict[str, Any]) -> None:
        atomic_write_bytes(self.manifest_path,
                           (json.dumps(manifest, indent=2, sort_keys=False) + "\n").encode())

    # -- runs ----------------------------------------------------------------------------------

    def run_path(self, run_id: str) -> Path:
        return self.runs_dir / f"{run_id}.parquet"

    def trace_path(self, run_id: str) -> Path:
        return self.traces_dir / f"{run_id}.parquet"

    def loose_files(self) -> list[Path]:
        """``runs/<run_id>.parquet`` files (temporary files, hidden, never count)."""
        if not self.runs_dir.is_dir():
            return []
        return [p for p in self.runs_dir.glob("*.parquet") if RUN_ID_RE.fullmatch(p.stem)]

    def part_files(self) -> list[Path]:
        """Compacted parts, oldest first."""
        if not self.parts_dir.is_dir():
            return []
        return sorted(p for p in self.parts_dir.glob("part-*.parquet") if PART_RE.fullmatch(p.name))

    def done_ids(self) -> set[str]:
        """Ids with a row: a loose run file or a row in a part (run :meth:`scan` first to set
        damaged files aside; readers such as :meth:`read_rows` skip them)."""
        ids = {p.stem for p in self.loose_files()}
        for part in self.part_files():
            ids.update(read_part_ids(part))
        return ids

    def scan(self, *, quarantine: bool = False, full: bool = False,
             log=None) -> Scan:
        """Check every loose run file (its footer and columns; ``full``: read it all) and, with
        ``quarantine`` (lock held), move the damaged ones to ``quarantine/`` with a one-line
        ``log`` each."""
        out = Scan()
        kinds = (  # (files, check, where the good ones go, what a damaged one costs)
            (self.part_files(), lambda p: check_part_file(p, schema=out.schema), out.parts,
             "its runs count"),
            (self.loose_in_order(), lambda p: check_run_file(p, full=full, schema=out.schema),
             out.loose, "the run counts"),
        )
        for files, check, good, cost in kinds:
            for path in files:
                reason = check(path)
                if reason is None:
                    good.append(path)
                    continue
                out.damaged.append((path, reason))
                if quarantine:
                    target = self.quarantine(path)
                    if log is not None:
                        log(f"warning: {path} is damaged ({reason}): moved to {target}; {cost} "
                            f"as not done and will run again")
        out.quarantined = len(self.quarantined_files())
        out.loose.sort()
        if quarantine:
            out.damaged = []
            self._schema = out.schema
        return out

    def loose_in_order(self) -> list[Path]:
        """The loose run files in the order they were stored (modification time, then name):
        the order in which the first row having a column fixes its type."""
        def key(path: Path):
            try:
                return (path.stat().st_mtime_ns, path.name)
            except OSError:
                return (0, path.name)

        return sorted(self.loose_files(), key=key)

    def declared_schema(self) -> "CampaignSchema":
        """The campaign's :class:`CampaignSchema` as the writer knows it (from its last
        quarantining scan, and the rows it wrote since), else from a scan of the files."""
        if self._schema is None:
            self._schema = self.scan().schema
        return self._schema

    def trace_files(self) -> list[Path]:
        """``traces/<run_id>.parquet`` files (temporary files, hidden, never count)."""
        if not self.traces_dir.is_dir():
            return []
        return sorted(p for p in self.traces_dir.glob("*.parquet") if RUN_ID_RE.fullmatch(p.stem))

    def damaged_traces(self, files: list[Path] | None = None, *,
                       full: bool = False) -> list[tuple[Path, str]]:
        """``(path, why)`` of every trace file (of ``files``, default all) that does not read,
        or that is not the trace of the run its name says: by its Parquet frame (the magic
        bytes at both ends, a footer that fits the file) and the run its footer names
        (:func:`~drifteval.sim.trace_io.trace_run_id`), cheap enough for every launch and
        query; with ``full`` also by reading it all."""
        out = []
        for path in self.trace_files() if files is None else files:
            try:
                reason = _trace_of_another_run(path)  # reads the frame too: one open a file
                if reason is None and full:
                    pq.ParquetFile(path).read(use_threads=False)
            except FileNotFoundError:
                continue
            except (OSError, pa.ArrowException, ValueError) as err:
                reason = error_reason(err)
            if reason is not None:
                out.append((path, reason))
        return out

    def quarantine_traces(self, *, log=None) -> set[str]:
        """Set the damaged trace files aside (lock held); the ids of their runs, which run again
        (a run is deterministic, so its row and its new trace are what they were)."""
        for path, reason in self.damaged_traces():
            target = self.quarantine(path, prefix=TRACE_PREFIX)
            if log is not None:
                log(f"warning: {path} is damaged ({reason}): moved to {target}; its run will "
                    f"run again")
        return self.traces_to_redo()

    def traces_to_redo(self) -> set[str]:
        """Runs whose trace was set aside and has not been written again (a launch killed
        before their rerun leaves them for the next one)."""
        ids = set()
        for path in self.quarantined_files():
            match = re.fullmatch(TRACE_PREFIX + r"([0-9a-f]{16})\.parquet(\.[0-9]+)?", path.name)
            if match and not self.trace_path(match.group(1)).exists():
                ids.add(match.group(1))
        return ids

    def quarantine(self, path: Path, prefix: str = "") -> Path:
        """Move ``path`` into ``quarantine/`` as ``prefix + name`` (a new name if one is
        taken); the new path."""
        self.quarantine_dir.mkdir(parents=True, exist_ok=True)
        target = self.quarantine_dir / (prefix + path.name)
        k = 1
        while target.exists():
            target = self.quarantine_dir / f"{prefix}{path.name}.{k}"
            k += 1
        os.replace(path, target)
        fsync_dir(path.parent)
        fsync_dir(self.quarantine_dir)
        return target

    def quarantined_files(self) -> list[Path]:
        if not self.quarantine_dir.is_dir():
            return []
        return sorted(p for p in self.quarantine_dir.iterdir() if not p.name.startswith("."))

    def write_result(self, result, run_spec, *, spec_hash: str, git_commit: str | None = None,
                     source_hash: str | None = None,
                     provenance: dict[str, Any] | None = None) -> None:
        """Trace first, then the row: the run is done when the row's file appears.
        ``provenance`` (:func:`drifteval.campaign.provenance.current`) fills the row's
        provenance columns; ``git_commit`` and ``source_hash`` alone are the older form."""
        row = dict(result.row)
        row["spec_hash"] = spec_hash
        if provenance is not None:
            row.update(provenance)
        else:
            row["git_commit"] = git_commit
            row["source_hash"] = source_hash
        declared = self.declared_schema()
        table = run_row_table(row, run_spec)
        refused = declared.misfit(table.schema)
        while refused is not None:  # a column would change its type: the run is an error
            row = refused_row(row, *refused)
            result.row.pop(refused[0], None)  # what the caller counts says so too
            result.row.update(status=row["status"], error=row["error"], message=row["message"])
            table = run_row_table(row, run_spec)
            refused = declared.misfit(table.schema)
        if result.trace is not None:
            from drifteval.sim.closed_loop import write_trace

            path = self.trace_path(result.run_id)
            _guard(path, lambda: write_trace(path, result.trace, run_spec.scenario,
                                             metrics=row, controller=run_spec.controller,
                                             run_id=result.run_id))
        elif self.trace_path(result.run_id).exists():  # a retried run that now failed early
            self.trace_path(result.run_id).unlink()
        meta = {RUN_SPEC_META_KEY: json.dumps(run_spec.to_dict(), sort_keys=True).encode()}
        atomic_write_parquet(self.run_path(result.run_id), table.replace_schema_metadata(meta))
        declared.add(table.schema, f"run {result.run_id} of arm {row.get('arm')!r}")

    def row_table(self, result, run_spec, *, spec_hash: str,
                  provenance: dict[str, Any]) -> pa.Table:
        """The one-row table :meth:`write_result` would store (without its metadata)."""
        return run_row_table({**result.row, "spec_hash": spec_hash, **provenance}, run_spec)

    def read_rows(self, run_ids: Iterable[str] | None = None,
                  columns: list[str] | None = None) -> pa.Table:
        """The live row of every run (or of ``run_ids``), sorted by run id; all columns of every
        file (missing ones null), or those of ``columns`` that exist (only they are read).
        Damaged loose files are skipped."""
        if columns is not None and "run_id" not in columns:
            columns = ["run_id", *columns]
        tables = []
        declared = CampaignSchema()  # files that do not fit it are skipped, as damaged ones
        for part in self.part_files():  # its footer's schema decides; only ``columns`` read
            try:
                schema = pq.read_schema(part)
            except (OSError, pa.ArrowException, ValueError):
                continue
            if declared.misfit(schema) is not None:
                continue
            table = read_part(part, columns)
            if table is not None:
                declared.add(schema, part.name)
                tables.append(table)
        wanted = None if run_ids is None else set(run_ids)
        for path in self.loose_in_order():
            if wanted is not None and path.stem not in wanted:
                continue
            read = read_loose_file(path, columns)
            if read is not None and declared.misfit(read[1]) is None:
                declared.add(read[1], path.name)
                tables.append(read[0])
        tables = [t.replace_schema_metadata(None) for t in tables]
        if not tables:
            empty = run_schema(0).empty_table()
            return empty if columns is None else empty.select(
                [c for c in columns if c in empty.column_names])
        table = live_rows(concat_rows(tables))
        if run_ids is not None:
            import pyarrow.compute as pc

            wanted = pa.array(sorted(set(run_ids)), pa.string())
            table = table.filter(pc.is_in(table["run_id"], value_set=wanted))
        return table

    # -- compaction ----------------------------------------------------------------------------

    def compact(self, *, min_files: int | None = None, log=None) -> int:
        """Move the loose run files into a new part (lock held): write it durably, then remove
        them; merge the parts if there are more than :data:`MAX_PARTS`. Returns the number of
        rows compacted (0: fewer than ``min_files`` loose files, nothing done). Damaged files
        are quarantined first. A row type conflict between files leaves them as they are."""
        if min_files is None:
            min_files = int(os.environ.get("DRIFTEVAL_COMPACT_MIN_FILES", COMPACT_MIN_FILES))
        scan = self.scan(quarantine=True, log=log)  # parts, and loose files by their footer
        parts = scan.parts
        n = 0
        if scan.loose and len(scan.loose) >= max(1, min_files):
            tables, read = [], []
            for p in scan.loose:  # read each once, fully: what the footer check cannot see
                table, reason = load_run_file(p)
                if table is None:
                    target = self.quarantine(p)
                    if log is not None:
                        log(f"warning: {p} is damaged ({reason}): moved to {target}; the run "
                            f"counts as not done and will run again")
                    continue
                tables.append(table.replace_schema_metadata(None))
                read.append(p)
            if not tables:
                return 0
            try:
                table = live_rows(concat_rows(tables))
            except (pa.ArrowInvalid, pa.ArrowTypeError, pa.ArrowNotImplementedError) as err:
                if log is not None:
                    log(f"warning: compaction skipped, the run files do not share one schema "
                        f"({error_reason(err)})")
                return 0
            path = self.add_part(table)
            for p in read:  # only now: the part is durable
                p.unlink(missing_ok=True)
            fsync_dir(self.runs_dir)
            parts = parts + [path]
            n = table.num_rows
        if len(parts) > MAX_PARTS:
            self._merge(parts)
        return n

    def add_part(self, table: pa.Table) -> Path:
        """Write ``table`` (rows of runs) as the next part, durably (lock held); its path."""
        path = self._next_part(self.part_files())
        atomic_write_parquet(path, live_rows(table), page_checksum=True, durable=True)
        return path

    def _next_part(self, parts: list[Path]) -> Path:
        last = int(PART_RE.fullmatch(parts[-1].name).group(1)) if parts else 0
        return self.parts_dir / f"part-{last + 1:08d}.parquet"

    def _merge(self, parts: list[Path]) -> None:
        """All parts into one (the newest row of each run wins), then remove the old ones."""
        table = live_rows(concat_rows([pq.read_table(p).replace_schema_metadata(None)
                                       for p in parts]))
        path = self._next_part(parts)
        atomic_write_parquet(path, table, page_checksum=True, durable=True)
        for p in parts:
            p.unlink(missing_ok=True)
        fsync_dir(self.parts_dir)

    # -- expected runs (a cache of the expansion) ----------------------------------------------

    @property
    def points_path(self) -> Path:
        return self.folder / "points.json"

    def read_points(self) -> list[dict[str, Any]]:
        """The points a search or an estimate has run so far (``points.json``; [] if none), each
        a set's values and scope (:func:`drifteval.campaign.expand.point_scope`). They are a
        record: the stages decide them again from the rows on every launch."""
        if not self.points_path.exists():
            return []
        try:
            points = json.loads(self.points_path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, ValueError) as err:
            raise StoreError(f"{self.points_path} is damaged ({error_reason(err)}); nothing was "
                             "changed: remove it, and the next run decides the points again "
                             "from the stored rows") from None
        if not isinstance(points, list):
            raise StoreError(f"{self.points_path} is damaged (not a list of points); remove it, "
                             "and the next run decides the points again from the stored rows")
        return points

    def write_points(self, points: list[dict[str, Any]]) -> None:
        atomic_write_bytes(self.points_path, (json.dumps(points) + "\n").encode())

    def read_expected(self, key: dict[str, Any]) -> pa.Table | None:
        """The cached expected-runs table if it was made for ``key`` (spec and source hash)."""
        try:
            table = read_parquet_columns(self.expected_path, None)
            meta = json.loads((table.schema.metadata or {}).get(EXPECTED_META_KEY, b"null"))
        except (OSError, ValueError, pa.ArrowException):
            return None
        return table.replace_schema_metadata(None) if meta == key else None

    def write_expected(self, table: pa.Table, key: dict[str, Any]) -> None:
        table = table.replace_schema_metadata({EXPECTED_META_KEY: json.dumps(key).encode()})
        atomic_write_parquet(self.expected_path, table)

    def clean_tmp(self) -> int:
        """Remove temporary files left by a killed writer (call with the lock held)."""
        n = 0
        for folder in (self.folder, self.runs_dir, self.parts_dir, self.traces_dir,
                       self.tables_dir, self.quarantine_dir):
            if folder.is_dir():
                for p in folder.glob(".*.tmp"):
                    p.unlink(missing_ok=True)
                    n += 1
        return n

    # -- lock ----------------------------------------------------------------------------------

    def acquire_lock(self) -> str | None:
        """Take the folder's lock; a note if a stale one was taken over. :class:`LockError` if a
        live process holds it."""
        existed = self.lock_path.exists()
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
            probe = os.open(self.lock_path, os.O_RDWR | os.O_CREAT, 0o644)
            os.close(probe)
        except OSError as err:
            raise StoreError(f"cannot use {self.folder} as a campaign folder: "
                             f"{err.strerror or error_reason(err)}"
                             f"{f' ({err.filename})' if err.filename else ''}") from None
        while True:
            fd = os.open(self.lock_path, os.O_RDWR | os.O_CREAT, 0o644)
            if not lock_fd(fd):
                holder = _read_lock(fd)
                os.close(fd)
                raise LockError(f"{self.folder} is in use by {_describe_holder(holder)}; wait "
                                f"for it to finish or stop it first") from None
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
        info = {"pid": os.getpid(), "host": socket.gethostname(), "started_at": utc_now()}
        try:
            os.ftruncate(fd, 0)
            os.pwrite(fd, json.dumps(info).encode(), 0)
            os.fsync(fd)
        except OSError as err:
            if not existed:
                self.lock_path.unlink(missing_ok=True)
            unlock(fd)
            raise StoreError(f"cannot write {self.lock_path}: {err.strerror or error_reason(err)}; "
                             f"nothing was changed") from None
        self._lock_fd = fd
        return note

    def release_lock(self) -> None:
        if self._lock_fd is None:
            return
        try:
            os.unlink(self.lock_path)  # while still holding it: nobody can take it in between
        except FileNotFoundError:
            pass
        unlock(self._lock_fd)
        self._lock_fd = None

    def lock_holder(self) -> dict[str, Any] | None:
        """Who holds the lock now (None if nobody)."""
        if not self.lock_path.exists():
            return None
        try:
            fd = os.open(self.lock_path, os.O_RDONLY)
        except FileNotFoundError:
            return None
        if not lock_fd(fd, shared=True):
            try:
                return _read_lock(fd) or {"pid": None, "host": None}
            finally:
                os.close(fd)
        unlock(fd)
        return None


# -- helpers ---------------------------------------------------------------------------------------


def _trace_of_another_run(path: Path) -> str | None:
    """Why the trace file ``path`` is not the trace of the run its name says (None: it is)."""
    from drifteval.sim.trace_io import trace_run_id

    named = trace_run_id(path)
    if named == path.stem:
        return None
    return ("names no run (not a trace of a campaign's run)" if named is None else
            f"is the trace of run {named!r}")


def _guard(path: Path, write) -> None:
    """Run ``write`` (which writes ``path`` atomically); an OSError becomes a :class:`StoreError`
    and any temporary file of ``path`` is removed."""
    try:
        write()
    except OSError as err:
        for tmp in path.parent.glob(f".{path.name}.*.tmp") if path.parent.is_dir() else ():
            tmp.unlink(missing_ok=True)
        raise StoreError(f"cannot write {path}: {err.strerror or error_reason(err)}; what was "
                         f"stored before is unchanged") from None


def atomic_write_bytes(path: Path, data: bytes) -> None:
    _guard(path, lambda: atomic_write(path, lambda f: f.write(data), durable=True))


def atomic_write_parquet(path: Path, table: pa.Table, *, page_checksum: bool = False,
                         durable: bool = False) -> None:
    """``durable``: also fsync the folder, so the rename survives a power cut (a compacted part,
    before the files it replaces are removed); a killed process never needs it."""
    _guard(path, lambda: atomic_write(
        path, lambda f: pq.write_table(table, f, write_page_checksum=page_checksum),
        durable=durable))


def utc_now() -> str:
    """The time now in UTC, to the second, as ISO 8601: the manifest's and the lock's stamps."""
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
            f"{holder.get('started_at', '?')}")
