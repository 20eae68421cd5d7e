"""Start-up benchmark: the fixed cost around the runs that a user iterating on a small study waits
for, each measured in fresh processes as a user meets it, with the JAX compilation cache warm
(the user's own cache, filled by a first round) and cold (an empty cache folder of its own):

- ``import``: ``python -c "import drifteval.cli"`` (what every command pays) and ``import drifteval.sim.closed_loop, drifteval.control.mpc.controller`` (what a run
  pays before it starts);
- ``first_run``: one process that runs the same S2 MPC run (800 m, 25 m/s, the paper's ice)
  twice, each run's wall time: the first pays the tracing, lowering and cache loading of every
  program it meets, the second nothing;
- ``simulate``: the process ``drifteval simulate --scenario s2 --controller mpc --speed 25
  --json`` against the run's own ``wall_time_s`` in its output;
- ``campaign``: a 12-run campaign (S2, 800 m, 3 ice sets, MPC and ESC at 20 and 25 m/s,
  ``--jobs 2``) from ``drifteval run``'s start to its end, against the sum of its rows'
  ``wall_time_s`` over the workers;
- ``help``, ``status``: the processes ``drifteval --help`` and ``drifteval status`` of that
  campaign's folder (commands that simulate nothing, and import no JAX).

``run_startup_bench(repeats, cold) -> dict``, ``format_startup_bench(d) -> str``. Medians of
``repeats`` (fresh processes each time); the machine is shared, so quote one run's figures.
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

CAMPAIGN = """\
[campaign]
name = "startup"
seed = 11
[scenario]
kind = "s2"
distance_m = 800
[ice]
sets = 3
patches = [
  { axle = "front", start_m = 147, length_m = { uniform = [5, 15] } },
  { axle = "rear", start_m = 415, length_m = { uniform = [5, 15] } },
]
[grid]
controller = ["mpc", "esc"]
v_ref_mps = [20, 25]
"""

_TWO_RUNS = """\
import json, sys, time
t0 = time.perf_counter()
from drifteval.sim.closed_loop import run
from drifteval.scenario.scenarios import make_scenario
t_import = time.perf_counter() - t0
walls = []
for _ in range(2):
    t = time.perf_counter()
    out = run(make_scenario("s2", 25.0), "mpc")
    walls.append(time.perf_counter() - t)
print(json.dumps({"import_s": t_import, "first_s": walls[0], "second_s": walls[1],
                  "status": out.status}))
"""


def _run(args: list[str], env: dict[str, str], cwd: Path | None = None) -> tuple[float, str]:
    t0 = time.perf_counter()
    proc = subprocess.run(args, capture_output=True, text=True, env=env, cwd=cwd)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(args[:4])} ... failed ({proc.returncode}): "
                           f"{proc.stderr[-400:]}")
    return wall, proc.stdout


def _round(env: dict[str, str], work: Path) -> dict[str, Any]:
    py = sys.executable
    out: dict[str, Any] = {}
    out["import_cli_s"], _ = _run([py, "-c", "import drifteval.cli"], env)
    out["import_models_s"], _ = _run([py, "-c", "import drifteval.sim.closed_loop, "
                                                "drifteval.control.mpc.controller"], env)
    wall, text = _run([py, "-c", _TWO_RUNS], env)
    two = json.loads(text.strip().splitlines()[-1])
    out.update(first_run_s=two["first_s"], second_run_s=two["second_s"], two_runs_process_s=wall)
    wall, text = _run([py, "-m", "drifteval.cli", "simulate", "--scenario", "s2",
                       "--controller", "mpc", "--speed", "25", "--json"], env)
    out.update(simulate_process_s=wall, simulate_run_s=json.loads(text)["wall_time_s"])
    spec = work / "startup.toml"
    spec.write_text(CAMPAIGN)
    results = work / f"results-{time.monotonic_ns()}"
    wall, _ = _run([py, "-m", "drifteval.cli", "run", str(spec), "--results", str(results),
                    "--jobs", "2"], env)
    from drifteval.campaign.store import CampaignStore

    rows = CampaignStore(results / "startup").read_rows(columns=["wall_time_s", "controller"])
    out.update(campaign_s=wall, campaign_runs=rows.num_rows,
               campaign_run_wall_sum_s=float(sum(rows["wall_time_s"].to_pylist())))
    out["help_s"], _ = _run([py, "-m", "drifteval.cli", "--help"], env)
    out["status_s"], _ = _run([py, "-m", "drifteval.cli", "status", str(results / "startup")], env)
    return out


def run_startup_bench(repeats: int = 3, cold: bool = True) -> dict[str, Any]:
    """The figures of the module docstring, warm (``repeats`` rounds after one that fills the
    cache) and, with ``cold``, once with an empty cache."""
    env = dict(os.environ)
    out: dict[str, Any] = {"repeats": repeats}
    with tempfile.TemporaryDirectory(prefix="drifteval-bench-startup-") as tmp:
        work = Path(tmp)
        _round(env, work)  # fills the user's cache with what the rounds need
        rounds = [_round(env, work) for _ in range(repeats)]
        out["warm"] = {k: statistics.median(r[k] for r in rounds) for k in rounds[0]}
        if cold:
            cold_env = {**env, "DRIFTEVAL_JAX_CACHE": str(work / "empty-cache")}
            out["cold"] = _round(cold_env, work)
    return out


def format_startup_bench(d: dict[str, Any]) -> str:
    lines = [f"start-up benchmark (fresh processes; warm: median of {d['repeats']})"]
    for name in ("warm", "cold"):
        if name not in d:
            continue
        r = d[name]
        extra = r["first_run_s"] - r["second_run_s"]
        lines += [
            f"  {name} cache:",
            f"    import drifteval.cli: {r['import_cli_s']:.2f} s; the models: "
            f"{r['import_models_s']:.2f} s",
            f"    one process, the same S2 MPC run twice: first {r['first_run_s']:.2f} s, second "
            f"{r['second_run_s']:.2f} s (the first pays {extra:.2f} s more)",
            f"    simulate (S2, MPC, 25 m/s): the process {r['simulate_process_s']:.2f} s, its run "
            f"{r['simulate_run_s']:.2f} s (+{r['simulate_process_s'] - r['simulate_run_s']:.2f} s)",
            f"    a {r['campaign_runs']}-run campaign (6 MPC, 6 ESC, --jobs 2): "
            f"{r['campaign_s']:.2f} s wall, its rows' wall time summed "
            f"{r['campaign_run_wall_sum_s']:.2f} s",
            f"    drifteval --help: {r['help_s']:.2f} s; drifteval status (that campaign): "
            f"{r['status_s']:.2f} s",
        ]
    return "\n".join(lines)
