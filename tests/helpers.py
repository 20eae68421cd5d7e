"""What several test modules share: the command line (in this process and as a subprocess), the
tiny campaign specs, a campaign folder's rows, synthetic results and folders written without a
simulation, a double-track state and a section of a report page. Fixtures are in conftest.py.

The campaign specs are small on purpose: the ESC on S2 over 150 m runs in about a second."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import pandas as pd
from typer.testing import CliRunner

from drifteval.campaign.expand import expand
from drifteval.campaign.runner import RunResult, config_columns
from drifteval.campaign.spec import parse_campaign
from drifteval.campaign.store import CampaignStore, metric_fields
from drifteval.cli import app

# -- the command line ------------------------------------------------------------------------------

DRIFTEVAL = [sys.executable, "-m", "drifteval.cli"]  # the command line as a subprocess
_runner = CliRunner()


def run_cli(*args):
    """The command line in this process; ``args`` may be paths or numbers."""
    return _runner.invoke(app, [str(a) for a in args])


def one_error_line(result, start: str = "Error: ", *, after_log: bool = False) -> str:
    """The error line of a command that failed as bad input (exit code 2): its only stderr line
    and nothing on stdout (``after_log``: the last stderr line, after a launch's log lines)."""
    assert result.exit_code == 2, result.output
    lines = result.stderr.strip().splitlines()
    errors = [line for line in lines if line.startswith("Error: ")]
    assert len(errors) == 1 and lines[-1] == errors[0], result.stderr
    assert errors[0].startswith(start) and (after_log or len(lines) == 1), result.stderr
    assert after_log or result.stdout == "", result.stdout
    assert "Traceback" not in result.output
    return errors[0]


def wait_until(condition, what: str, timeout_s: float = 60.0, procs=()) -> None:
    """Poll ``condition`` every 20 ms; fail if it takes longer than ``timeout_s`` or one of
    ``procs`` (subprocesses it depends on) exits first."""
    t0 = time.monotonic()
    while not condition():
        for proc in procs:
            assert proc.poll() is None, f"{proc.args} exited while waiting for {what}"
        assert time.monotonic() - t0 < timeout_s, f"timed out waiting for {what}"
        time.sleep(0.02)


def wait_for_run_file(folder: Path, proc: subprocess.Popen, timeout_s: float = 180.0) -> None:
    """Until the campaign ``proc`` launches in ``folder`` has stored its first run."""
    wait_until(lambda: bool(list((folder / "runs").glob("*.parquet"))), "a stored run",
               timeout_s, procs=(proc,))


# -- campaign specs --------------------------------------------------------------------------------


def write_spec(path: Path, *, name="c", seed=1, sets=3, speeds=(20, 25), controllers=("esc",),
               distance_m=150) -> Path:
    """An S2 campaign with a front and a rear patch of drawn lengths (``sets`` x ``speeds`` x
    ``controllers`` runs) written to ``path``."""
    path.write_text(f"""
[campaign]
name = "{name}"
seed = {seed}
[scenario]
kind = "s2"
distance_m = {distance_m}
[ice]
sets = {sets}
patches = [
  {{ axle = "front", start_m = 40, length_m = {{ uniform = [5, 15] }} }},
  {{ axle = "rear", start_m = 90, length_m = {{ uniform = [5, 15] }} }},
]
[grid]
controller = {json.dumps(list(controllers))}
v_ref_mps = {json.dumps(list(speeds))}
""")
    return path


# Two ESC runs at 20 m/s, one rear patch each.
TWO_RUN_SPEC = """
[campaign]
name = "st"
seed = 1
[scenario]
kind = "s2"
distance_m = 150
[ice]
sets = 2
patches = [ { axle = "rear", start_m = 60, length_m = { uniform = [5, 15] } } ]
[grid]
controller = ["esc"]
v_ref_mps = [20]
"""

# Adaptive campaigns (drifteval.analysis.adaptive), templates with a ``{name}`` field: the ESC at
# 25 m/s over one front patch of a length drawn on [5, 40] m.
ADAPTIVE_BASE = """
[campaign]
name = "{name}"
seed = 5
[scenario]
kind = "s2"
distance_m = 150
[ice]
patches = [{{ axle = "front", start_m = 40, length_m = {{ uniform = [5, 40] }} }}]
[grid]
controller = ["esc"]
v_ref_mps = [25]
"""
# an estimate of three stages of 20 runs; a sideslip limit of 2 deg makes most runs 'fail', so
# the estimate reaches its estimation stages
ADAPTIVE_STAGES = """
[failure]
event = "spun"
spin_limit_deg = 2
[estimate]
runs_per_stage = 20
max_runs = 60
target_rel_halfwidth = 0.05
"""
# a TPE search of 8 points in batches of 4
ADAPTIVE_SEARCH = ADAPTIVE_BASE + """
[search]
method = "tpe"
runs = 8
batch = 4
"""


# -- a campaign folder's rows ----------------------------------------------------------------------


def rows(folder: Path) -> pd.DataFrame:
    """Every row of the campaign in ``folder``, in run-id order."""
    frame = CampaignStore(folder).read_rows().to_pandas()
    return frame.sort_values("run_id").reset_index(drop=True)


# what differs between two runs of the same row: where, when and how fast it ran
VOLATILE = {"host", "worker_pid", "worker_core", "worker_core_shared", "started_at",
            "wall_time_s", "batch_size", "batch_id", "esc_solve_ms_median", "git_commit",
            "source_hash"}


def reproducible_rows(folder: Path) -> pd.DataFrame:
    """:func:`rows` without the :data:`VOLATILE` columns: what a rerun must give bit for bit."""
    frame = rows(folder)
    return frame[[c for c in frame.columns if c not in VOLATILE]]


# -- synthetic results and folders (no simulation) -------------------------------------------------


def fake_result(run, **metrics) -> RunResult:
    """An ``ok`` result of ``run`` with made-up metrics (``metrics`` overrides them)."""
    row = config_columns(run)
    row.update(mean_abs_lat_err_m=0.1, max_abs_lat_err_m=0.5, max_abs_beta_deg=3.0,
               departed=False, aborted=False, status="ok", message="reached", error=None,
               host="h", worker_pid=1, worker_core=0, worker_core_shared=False,
               started_at=datetime.now(timezone.utc), wall_time_s=0.1, drifteval_version="0")
    row.update(metrics)
    return RunResult(run_id=run.run_id, row=row, trace=None)


def blank_metrics() -> dict:
    """An ``ok`` row's harness columns with every metric missing (NaN, bools False)."""
    row = {name: (False if str(kind) == "bool" else math.nan) for name, kind in metric_fields()}
    return {**row, "status": "ok", "error": None, "message": "reached s = 800 m",
            "host": "testhost", "git_commit": "abc123", "drifteval_version": "0.1.0",
            "spec_hash": "feedbeef", "wall_time_s": 1.0,
            "started_at": pd.Timestamp("2025-01-01T00:00:00Z")}


def write_folder(folder: Path, spec_text: str, metrics) -> tuple[Path, pd.DataFrame]:
    """A campaign folder holding every run of ``spec_text`` as rows of ``metrics(spec)``; the
    folder and the rows."""
    campaign = parse_campaign(spec_text, source=f"{folder.name}.toml")
    (folder / "runs").mkdir(parents=True)
    runs = expand(campaign)
    manifest = {"format": 1, "campaign": campaign.name, "spec_source": f"{folder.name}.toml",
                "spec_text": spec_text, "spec": campaign.to_dict(),
                "spec_hash": campaign.spec_hash(), "n_runs": len(runs),
                "drifteval_version": "0.1.0", "git_commit": "abc123",
                "created_at": "2025-01-01T00:00:00+00:00",
                "updated_at": "2025-01-01T01:00:00+00:00", "history": []}
    (folder / "manifest.json").write_text(json.dumps(manifest))
    table = [{**config_columns(s), **metrics(s)} for s in runs]
    for row in table:
        pd.DataFrame([row]).to_parquet(folder / "runs" / f"{row['run_id']}.parquet", index=False)
    return folder, pd.DataFrame(table)


# -- states and pages ------------------------------------------------------------------------------


def double_track_state(X=0.0, Y=0.0, psi=0.0, vx=0.0, vy=0.0, r=0.0, s=0.0, e=0.0,
                       theta=0.0) -> np.ndarray:
    """A double-track state ``x: (dt.NX,)`` with these entries and zeros elsewhere."""
    from drifteval.vehicle import double_track as dt  # JAX, for the modules that need it

    x = np.zeros(dt.NX)
    x[[dt.IX, dt.IY, dt.IPSI, dt.IVX, dt.IVY, dt.IR, dt.IS, dt.IE, dt.ITHETA]] = (
        X, Y, psi, vx, vy, r, s, e, theta)
    return x


def page_section(page: str, title: str) -> str:
    """The page from the heading starting with ``title`` to the next heading, whitespace
    collapsed."""
    start = page.index(f"<h2>{title}")
    end = page.find("<h2>", start + 4)
    return " ".join(page[start:end if end > 0 else None].split())


def digests(campaign) -> tuple[int, str, str]:
    """A campaign's golden digest: ``(runs, sha256 of the run ids in run order, sha256 of the
    dry run's lines)``, the hashes cut to 24 hex digits."""
    import hashlib

    from drifteval.campaign.expand import iter_runs
    from drifteval.campaign.planning import dry_run_lines

    results = "/nonexistent/drifteval-results"
    ids = "".join(r.run_id for r in iter_runs(campaign))
    lines = "\n".join(dry_run_lines(campaign, results)).replace(results, "<results>")
    return (campaign.n_runs, hashlib.sha256(ids.encode()).hexdigest()[:24],
            hashlib.sha256(lines.encode()).hexdigest()[:24])
