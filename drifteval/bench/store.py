"""Store benchmark: the campaign store at scale, with fake rows written through the real code.

``drifteval bench store N`` makes a campaign of N runs (S2, ESC and MPC at two speeds: N/4 ice
sets) and writes a fake row for every run through the store: the first ``per_run_files`` with
:meth:`CampaignStore.write_result` (one file per run, as the pool's parent does) and then
compacted as a launch does, the rest straight into parts of ``chunk`` rows
(:meth:`CampaignStore.add_part`, what compaction writes; the same rows as
:meth:`CampaignStore.row_table`): each per-run file is fsynced, so writing every row that way
would time the disk's fsync rather than the store. Then it times, each in a fresh ``drifteval``
process as a user runs them (interpreter start-up and imports included), and in this process:

- ``table``: Table I of all N runs (DuckDB over the compacted parts);
- ``status``: the status table;
- ``resume check``: ``drifteval resume`` of the complete campaign: lock, manifest and provenance
  checks, compaction check, expected and done runs, nothing to run, the tables rewritten;
- ``run --dry-run`` of a spec of ``dry_run_runs`` runs (default 10^6, S2 with 4 runs per set):
  wall time and peak memory (max RSS) of the process, which streams the expansion.

Also reported: the expansion of the N runs (``expected``: done once per spec and cached in the
folder), the writing, the check of a row against the campaign's schema
(:class:`~drifteval.campaign.schema.CampaignSchema`, part of each write) and the compaction.
``run_store_bench(n_runs) -> dict``, ``format_store_bench(d) -> str``.
"""

from __future__ import annotations

import itertools
import math
import shutil
import subprocess
import sys
import tempfile
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, NamedTuple

SPEC = """\
[campaign]
name = "{name}"
seed = 7
[scenario]
kind = "s2"
distance_m = 800
[ice]
sets = {sets}
patches = [
  {{ axle = "front", start_m = 147, length_m = {{ uniform = [5, 15] }} }},
  {{ axle = "rear", start_m = 415, length_m = {{ uniform = [5, 15] }} }},
  {{ axle = "both", start_m = 600, length_m = {{ uniform = [5, 15] }} }},
]
[grid]
controller = ["mpc", "esc"]
v_ref_mps = [15, 25]
"""
RUNS_PER_SET = 4


def _fake_result(spec, rng):
    from drifteval.campaign.runner import RunResult, config_columns

    row = config_columns(spec)
    failed = rng.random() < 0.01
    lat = float(rng.gamma(2.0, 0.2))
    row.update(mean_abs_lat_err_m=None if failed else lat,
               max_abs_lat_err_m=None if failed else 4.0 * lat,
               max_abs_beta_deg=None if failed else float(rng.uniform(0.0, 20.0)),
               departed=None if failed else bool(4.0 * lat > 1.85), aborted=False,
               max_off_road_m=0.0, collided=False, min_clearance_m=float("nan"),
               min_speed_mps=spec.v_ref_mps - 1.0, distance_m=800.0, sim_time_s=40.0,
               status="error" if failed else "ok", message="fake",
               error="fake failure" if failed else None, host="bench", worker_pid=1,
               worker_core=0, worker_core_shared=False,
               started_at=datetime.now(timezone.utc), wall_time_s=1.0)
    return RunResult(run_id=spec.run_id, row=row, trace=None)


# Runs ``drifteval ARGS`` as the child of a small launcher: Linux keeps a process's peak RSS
# across fork and exec, so a child forked by this (large) process would report this process's
# peak; one forked by a fresh interpreter starts from that interpreter's few MiB.
_LAUNCHER = """\
import os, subprocess, sys, time
out, err = sys.argv[1], sys.argv[2]
with open(err, "wb") as stderr:
    t0 = time.perf_counter()
    proc = subprocess.Popen(sys.argv[3:], stdout=subprocess.DEVNULL, stderr=stderr)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
with open(out, "w") as f:
    f.write(f"{wall!r} {os.waitstatus_to_exitcode(status)} {usage.ru_maxrss}")
"""


def _timed_process(args: list[str]) -> dict[str, float]:
    """Wall time and peak memory (max RSS) of ``drifteval ARGS`` in a fresh process (its
    output discarded), as a user runs it: interpreter start-up and imports included."""
    with tempfile.TemporaryDirectory(prefix="drifteval-bench-") as tmp:
        out, err = Path(tmp) / "out", Path(tmp) / "err"
        subprocess.run([sys.executable, "-c", _LAUNCHER, str(out), str(err), sys.executable,
                        "-m", "drifteval.cli", *args], check=True)
        wall, code, maxrss_kib = out.read_text().split()
        if int(code) != 0:
            raise RuntimeError(f"drifteval {' '.join(args)} failed: {err.read_text()[-500:]}")
    return {"wall_s": float(wall), "max_rss_mib": int(maxrss_kib) / 1024.0}


def run_store_bench(n_runs: int = 100_000, *, folder: str | Path | None = None,
                    chunk: int = 10_000, per_run_files: int = 2_000,
                    dry_run_runs: int = 1_000_000, keep: bool = False) -> dict[str, Any]:
    """The benchmark of the module docstring: a campaign of ``n_runs`` fake runs in ``folder``
    (None: a temporary folder, removed afterwards unless ``keep``), written, then read back.
    Returns the timings by name (:func:`format_store_bench` prints them)."""
    from drifteval.campaign.planning import run_source
    from drifteval.campaign.store import CampaignStore

    work = Path(folder) if folder else Path(tempfile.mkdtemp(prefix="drifteval-bench-store-"))
    work.mkdir(parents=True, exist_ok=True)
    out: dict[str, Any] = {"n_runs": n_runs, "folder": str(work)}
    try:
        campaign = _bench_campaign(work, "bench", n_runs)
        out["n_runs"] = campaign.n_runs
        store = CampaignStore(work / "results" / "bench")
        runs = run_source(campaign)
        out.update(_write_store(campaign, store, runs, chunk=chunk, per_run_files=per_run_files))
        out["n_parts"] = len(store.part_files())
        out["parts_mib"] = sum(p.stat().st_size for p in store.part_files()) / 2**20
        out.update(_time_reads(campaign, store, runs))
        if dry_run_runs:
            out.update(_time_dry_run(work, dry_run_runs))
    finally:
        if not keep and folder is None:
            shutil.rmtree(work, ignore_errors=True)
    return out


class _RowMaker(NamedTuple):
    """What a fake row of the campaign is written with: the store, the spec's hash, the
    provenance and the generator of the fake metrics."""

    store: Any
    spec_hash: str
    provenance: Any
    rng: Any

    def row_table(self, spec):
        return self.store.row_table(_fake_result(spec, self.rng), spec,
                                    spec_hash=self.spec_hash, provenance=self.provenance)


def _bench_campaign(work: Path, name: str, n_runs: int):
    """The campaign of :data:`SPEC` with at least ``n_runs`` runs, its spec in ``work``."""
    from drifteval.campaign.spec import parse_campaign

    spec_path = work / f"{name}.toml"
    spec_path.write_text(SPEC.format(name=name, sets=max(1, math.ceil(n_runs / RUNS_PER_SET))))
    return parse_campaign(spec_path.read_text(), str(spec_path))


def _write_store(campaign, store, runs, *, chunk: int, per_run_files: int) -> dict[str, Any]:
    """Every run's fake row into ``store``, under its lock: the expansion, the manifest, the
    first ``per_run_files`` rows one file each and compacted, the check of a row against the
    schema, the rest in parts of ``chunk`` rows. Returns their timings."""
    import numpy as np

    from drifteval.campaign import provenance
    from drifteval.campaign.aggregate import expected_runs, write_expected
    from drifteval.campaign.folder import new_manifest

    prov = provenance.current()
    out: dict[str, Any] = {}
    t0 = time.perf_counter()
    expected = expected_runs(campaign, runs=runs)
    out["expand_s"] = time.perf_counter() - t0
    store.acquire_lock()
    try:
        store.write_manifest(new_manifest(campaign, expected.num_rows, prov))
        write_expected(campaign, store, expected)
        maker = _RowMaker(store, campaign.spec_hash(), prov, np.random.default_rng(1))
        source = runs()
        out.update(_write_files_and_compact(maker, source, min(per_run_files, campaign.n_runs)))
        out["schema_check_us_per_run"] = _time_schema_check(maker, runs)
        out["bulk_write_s"] = _write_parts(maker, source, chunk)
    finally:
        store.release_lock()
    return out


def _write_files_and_compact(maker: _RowMaker, source, n_files: int) -> dict[str, Any]:
    """The next ``n_files`` rows of ``source`` one file each, as the pool's parent writes
    them, then compacted as a launch does."""
    store = maker.store
    t0 = time.perf_counter()
    for spec in itertools.islice(source, n_files):
        store.write_result(_fake_result(spec, maker.rng), spec, spec_hash=maker.spec_hash,
                           provenance=maker.provenance)
    t1 = time.perf_counter()
    store.compact(min_files=1)
    t2 = time.perf_counter()
    return {"n_written_as_files": n_files, "write_ms_per_run": 1e3 * (t1 - t0) / n_files,
            "compact_ms_per_run": 1e3 * (t2 - t1) / n_files}


def _time_schema_check(maker: _RowMaker, runs, n_rows: int = 500) -> float:
    """Microseconds per row of the check against the campaign's schema that
    :meth:`CampaignStore.write_result` makes, over the first ``n_rows`` runs."""
    sample = [maker.row_table(s) for s in itertools.islice(runs(), n_rows)]
    declared = maker.store.declared_schema()
    t0 = time.perf_counter()
    for table in sample:
        if declared.misfit(table.schema) is None:
            declared.add(table.schema, "bench")
    return 1e6 * (time.perf_counter() - t0) / len(sample)


def _write_parts(maker: _RowMaker, source, chunk: int) -> float:
    """The rest of ``source`` in parts of ``chunk`` rows (what compaction writes: the same
    rows); seconds taken."""
    import pyarrow as pa

    t0 = time.perf_counter()
    while True:
        batch = list(itertools.islice(source, chunk))
        if not batch:
            break
        rows = [maker.row_table(s) for s in batch]
        maker.store.add_part(pa.concat_tables(rows, promote_options="permissive"))
    return time.perf_counter() - t0


def _time_reads(campaign, store, runs) -> dict[str, Any]:
    """Table I, the status table and the resume check: in this process (imports done), then
    each as a user runs it, in a fresh process."""
    from drifteval.campaign.aggregate import status_table, summary_table
    from drifteval.campaign.planning import plan

    out: dict[str, Any] = {}
    for name, call in (("table", lambda: summary_table(campaign, store)),
                       ("status", lambda: status_table(campaign, store)),
                       ("resume_check", lambda: plan(campaign, store=store, runs=runs))):
        t0 = time.perf_counter()
        call()
        out[f"{name}_in_process_s"] = time.perf_counter() - t0
    out["table_cli"] = _timed_process(["table", str(store.folder)])
    out["status_cli"] = _timed_process(["status", str(store.folder)])
    out["resume_check_cli"] = _timed_process(["resume", str(store.folder), "--jobs", "1",
                                              "--allow-code-change"])  # edits meanwhile
    return out


def _time_dry_run(work: Path, dry_run_runs: int) -> dict[str, Any]:
    """``drifteval run --dry-run`` of a spec of at least ``dry_run_runs`` runs, in a fresh
    process: wall time and peak memory."""
    dry = work / "dry.toml"
    dry_sets = max(1, math.ceil(dry_run_runs / RUNS_PER_SET))
    dry.write_text(SPEC.format(name="dry", sets=dry_sets))
    return {"dry_run_runs": dry_sets * RUNS_PER_SET,
            "dry_run_cli": _timed_process(["run", str(dry), "--dry-run", "--results",
                                           str(work / "results")])}


def format_store_bench(d: dict[str, Any]) -> str:
    lines = [f"store benchmark: {d['n_runs']} fake runs (S2, ESC and MPC at 2 speeds)",
             f"  expansion of the runs (once per spec, cached): {d['expand_s']:.1f} s",
             f"  one file per run (first {d['n_written_as_files']} runs): "
             f"{d['write_ms_per_run']:.2f} ms per run written, {d['compact_ms_per_run']:.2f} ms "
             f"per run compacted; the rest in parts: {d['bulk_write_s']:.1f} s -> "
             f"{d['n_parts']} part(s), {d['parts_mib']:.1f} MiB",
             f"  the schema check of a row before it is written: "
             f"{d['schema_check_us_per_run']:.1f} us per run"]
    for name, label in (("table", "table"), ("status", "status"),
                        ("resume_check", "resume check (resume, nothing left)")):
        cli = d[f"{name}_cli"]["wall_s"]
        lines.append(f"  {label}: {cli:.2f} s as a command, {d[f'{name}_in_process_s']:.2f} s "
                     f"in-process")
    if "dry_run_cli" in d:
        lines.append(f"  run --dry-run of {d['dry_run_runs']} runs: "
                     f"{d['dry_run_cli']['wall_s']:.1f} s, peak memory "
                     f"{d['dry_run_cli']['max_rss_mib']:.0f} MiB")
    return "\n".join(lines)
