"""``drifteval bench mpc``: the MPC's real-time performance and solution quality, closed loop.

Runs S2 at 25 m/s with the paper's ice patches (front, rear and both-axle patches: the paper's
hardest S2 run) and reports, over all replanning steps after the first (cold) one: solve time
median / p90 / p99 / max, SQP and OSQP iterations, the split into linearisation (the JAX call),
QP update (OSQP's refactorisation) and OSQP iterations, and the closed-loop quality (RMS and max
lateral error). The same controller then runs once with a tight QP tolerance and more SQP
iterations, so the two can be compared. Fresh-process compile time is measured in subprocesses
with an empty and with a filled persistent cache (never by forking).

The process is pinned to one core while measuring (design.md: XLA's thread pool on 2 cores
doubles the JAX call), and the affinity restored afterwards.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np

TIGHT = dict(osqp_eps=1e-6, sqp_iters=8, sqp_step_tol=1e-6, osqp_max_iter=20000)

_COMPILE_SNIPPET = r"""
import time, json
t0 = time.perf_counter()
import drifteval
from drifteval.scenario.scenarios import make_scenario
from drifteval.control.mpc import MPCController
from drifteval.control.base import Measurement
from drifteval.sim.closed_loop import initial_state, initial_input
from drifteval.vehicle import double_track as dt
import numpy as np
t1 = time.perf_counter()
sc = make_scenario("s2", 25.0)
ctl = MPCController()
st = ctl.init(sc)
x = initial_state(sc); u = initial_input(sc)
meas = Measurement(0.0, np.asarray(dt.to_single_track(ctl.vp, x)), x, u)
ctl.step(st, meas)
t2 = time.perf_counter()
print(json.dumps({"import_s": t1 - t0, "first_solve_s": t2 - t1}))
"""


def _compile_times() -> dict:
    """Fresh-process start-up: empty cache, then the same (now filled) cache."""
    out = {}
    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ, DRIFTEVAL_JAX_CACHE=cache)
        for label in ("cold", "cached"):
            t0 = time.perf_counter()
            proc = subprocess.run(
                [sys.executable, "-c", _COMPILE_SNIPPET], env=env, capture_output=True, text=True
            )
            wall = time.perf_counter() - t0
            if proc.returncode != 0:
                raise RuntimeError(f"compile-time subprocess failed:\n{proc.stderr[-2000:]}")
            d = json.loads(proc.stdout.strip().splitlines()[-1])
            out[label] = {"process_wall_s": wall, **d}
    return out


def _pct(a, p) -> float:
    return float(np.percentile(np.asarray(a, dtype=float), p))


def _closed_loop(scenario, **mpc_options) -> dict:
    from drifteval.control.mpc import MPCController, MPCParams
    from drifteval.sim.closed_loop import run

    ctl = MPCController(MPCParams(**mpc_options))
    out = run(scenario, ctl, trace_every=1)
    st = ctl.last_state
    ms = np.asarray(st.solve_ms)
    lat = (out.trace["e_m"] - scenario.e_ref_m).to_numpy()
    return {
        "status": out.status,
        "replans": int(len(ms)),
        "solve_ms": {
            "median": _pct(ms, 50), "p90": _pct(ms, 90), "p99": _pct(ms, 99),
            "max": float(ms.max()),
        },
        "split_ms_median": {
            "linearise": _pct(st.t_lin_ms, 50), "qp_update": _pct(st.t_upd_ms, 50),
            "osqp_solve": _pct(st.t_qp_ms, 50),
        },
        "split_ms_total": {
            "linearise": float(np.sum(st.t_lin_ms)), "qp_update": float(np.sum(st.t_upd_ms)),
            "osqp_solve": float(np.sum(st.t_qp_ms)), "all": float(ms.sum()),
        },
        "sqp_iters": {"mean": float(np.mean(st.sqp_iters)), "max": int(np.max(st.sqp_iters))},
        "osqp_iters": {
            "median": _pct(st.osqp_iters, 50), "p99": _pct(st.osqp_iters, 99),
            "max": int(np.max(st.osqp_iters)),
        },
        "qp_capped": int(np.sum(st.qp_capped)),
        "fallbacks": int(st.fallbacks),
        "rms_lat_err_m": float(np.sqrt(np.mean(lat**2))),
        "max_abs_lat_err_m": out.metrics["max_abs_lat_err_m"],
        "mean_abs_lat_err_m": out.metrics["mean_abs_lat_err_m"],
        "max_abs_beta_deg": out.metrics["max_abs_beta_deg"],
        "min_speed_mps": out.metrics["min_speed_mps"],
        "sim_time_s": out.metrics["sim_time_s"],
        "wall_time_s": out.metrics["wall_time_s"],
    }  # fmt: skip


def run_mpc_bench(speed_mps: float = 25.0, tight: bool = True, compile_times: bool = True) -> dict:
    from drifteval.control.mpc import MPCParams
    from drifteval.scenario.scenarios import make_scenario

    scenario = make_scenario("s2", speed_mps)
    default = MPCParams()
    result = {
        "scenario": "s2", "v_ref_mps": speed_mps,
        "osqp_eps": default.osqp_eps, "sqp_iters_per_replan": default.sqp_iters,
        "control_period_s": scenario.control_period_s,
    }  # fmt: skip
    affinity = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
    try:
        if affinity:
            os.sched_setaffinity(0, {min(affinity)})
        result["default"] = _closed_loop(scenario)
        if tight:
            result["tight"] = {"settings": TIGHT, **_closed_loop(scenario, **TIGHT)}
    finally:
        if affinity:
            os.sched_setaffinity(0, affinity)
    if compile_times:
        result["compile"] = _compile_times()
    return result


def format_mpc_bench(d: dict) -> str:
    lines = [f"MPC closed loop, S2 at {d['v_ref_mps']:g} m/s (paper ice patches), one core"]
    for label in ("default", "tight"):
        if label not in d:
            continue
        r = d[label]
        s = r["solve_ms"]
        if label == "default":
            name = f"default (eps {d['osqp_eps']:g}, {d['sqp_iters_per_replan']} SQP it/replan)"
        else:
            name = f"tight (eps {r['settings']['osqp_eps']:g}, {r['settings']['sqp_iters']} SQP it)"
        lines += [
            f"  {name}: {r['replans']} replans, status {r['status']}",
            f"    solve ms: median {s['median']:.2f}  p90 {s['p90']:.2f}  p99 {s['p99']:.2f}  "
            f"max {s['max']:.2f}",
            "    split (median ms): linearise {linearise:.2f}  qp update {qp_update:.2f}  "
            "osqp {osqp_solve:.2f}".format(**r["split_ms_median"]),
            f"    SQP iters mean {r['sqp_iters']['mean']:.2f} (max {r['sqp_iters']['max']}); "
            f"OSQP iters median {r['osqp_iters']['median']:.0f} p99 {r['osqp_iters']['p99']:.0f}"
            f" max {r['osqp_iters']['max']}; capped QPs {r['qp_capped']}; "
            f"fallbacks {r['fallbacks']}",
            f"    quality: RMS lat err {r['rms_lat_err_m']:.4f} m, max {r['max_abs_lat_err_m']:.3f}"
            f" m, max |beta| {r['max_abs_beta_deg']:.1f} deg, min V {r['min_speed_mps']:.2f} m/s",
            f"    {r['sim_time_s']:.1f} s simulated in {r['wall_time_s']:.1f} s wall",
        ]
    for label, c in d.get("compile", {}).items():
        lines.append(
            f"  fresh process, {label} cache: import {c['import_s']:.2f} s, first solve "
            f"(trace + compile + solve) {c['first_solve_s']:.2f} s, process "
            f"{c['process_wall_s']:.2f} s"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    d = run_mpc_bench()
    print(json.dumps(d, indent=2) if "--json" in argv else format_mpc_bench(d))


if __name__ == "__main__":
    main()
