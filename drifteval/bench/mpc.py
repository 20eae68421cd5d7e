"""``drifteval bench mpc``: the MPC's real-time performance and solution quality, closed loop.

Runs S2 at 25 m/s with the paper's ice patches (front, rear and both-axle patches: the paper's
hardest S2 run) and reports, over all replanning steps after the first (cold) one: solve time
median / p90 / p99 / max / mean (the mean sets a campaign's time), SQP and OSQP iterations, the
split into linearisation (the JAX call), QP update (OSQP's refactorisation) and OSQP
iterations, and the closed-loop quality (RMS and max lateral error), and the closed loop's time
per 20 ms period split into the solver, the rest of the controller step, the jitted plant
period, the trace, the metrics and the loop itself. The
same controller then runs once with a tight QP tolerance and more SQP iterations, so the two
can be compared, and once on S1 at 32 m/s (the slowest replans of Table I's scenarios).

A single S2 run's metrics move by a few percent under ANY round-off-level change (measured on
the code before the OSQP settings were tuned: moving the start by 1 nm moved the RMS lateral
error by 1.4% and the peak sideslip by 0.7 deg; by 1 um, 1 mm: 1.0%, 4.5%; the tight solve
spreads as much, its peak sideslip 17-24 deg), because the MPC on ice amplifies round-off. So default and tight are
compared by their medians over five starts a round-off apart (``START_OFFSETS_M``), each
start's values listed. Fresh-process compile time is measured in subprocesses with an empty and
with a filled persistent cache (never by forking).

Every thread of the process, XLA's pool thread included, is pinned to one core while measuring,
as in a campaign worker (docs/design.md, "XLA's threads on a small machine"), and
each thread's affinity restored afterwards.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from types import SimpleNamespace

import numpy as np

from drifteval._jax import pinned_to_one_core

# The reference: a tight tolerance, SQP to convergence, and OSQP's strictest termination (its
# duality-gap test too, which the default leaves out), whatever the default's ADMM settings are.
TIGHT = dict(
    osqp_eps=1e-6, sqp_iters=8, sqp_step_tol=1e-6, osqp_max_iter=20000,
    osqp_check_dualgap=True, osqp_adaptive_rho=True, osqp_check_termination=10, osqp_alpha=1.6,
    osqp_scaling=10,
)
S1_SPEED_MPS = 32.0
START_OFFSETS_M = (0.0, 1e-9, 1e-6, 1e-3, 2e-3)  # default vs tight: starts a round-off apart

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


class _Timers:
    """Wall time spent in the closed loop's stages during one run (module functions wrapped for
    the run's duration): the controller step (the solver and its bookkeeping), the jitted plant
    period with its transfer, the trace rows and frame, the metrics; the rest is the loop."""

    def __init__(self) -> None:
        self.s = {"controller": 0.0, "plant_period": 0.0, "trace": 0.0, "metrics": 0.0}
        self._undo: list = []

    def wrap(self, obj, name: str, key: str) -> None:
        original = getattr(obj, name)

        def timed(*args, **kwargs):
            t0 = time.perf_counter()
            try:
                out = original(*args, **kwargs)
                if key == "plant_period":  # the transfer belongs to the period
                    out = tuple(np.asarray(o) for o in out)
                return out
            finally:
                self.s[key] += time.perf_counter() - t0

        setattr(obj, name, timed)
        self._undo.append((obj, name, original))

    def wrap_bound(self, obj, name: str, key: str) -> None:
        """Time the calls of ``obj.name.bind(...)``'s callables (a precompiled function that the
        loop binds once per run)."""
        original = getattr(obj, name)
        timers = self

        class Bound:
            def __getattr__(self, attr):
                return getattr(original, attr)

            def bind(self, **statics):
                call = original.bind(**statics)
                holder = SimpleNamespace(call=call)
                timers.wrap(holder, "call", key)
                return holder.call

        setattr(obj, name, Bound())
        self._undo.append((obj, name, original))

    def restore(self) -> None:
        for obj, name, original in reversed(self._undo):
            setattr(obj, name, original)


def _closed_loop(scenario, trace_every: int = 1, **mpc_options) -> dict:
    from drifteval.control.mpc import MPCController, MPCParams
    from drifteval.control.mpc.controller import replan_log
    from drifteval.sim import host_loop
    from drifteval.sim.closed_loop import run

    ctl = MPCController(MPCParams(**mpc_options), scenario.vehicle)
    run(scenario.replace(distance_m=20.0), ctl)  # compile outside the clock
    timers = _Timers()
    timers.wrap(ctl, "step", "controller")
    timers.wrap_bound(host_loop, "advance_period", "plant_period")
    timers.wrap(host_loop._Rows, "add", "trace")
    timers.wrap(host_loop, "trace_frame", "trace")
    timers.wrap(host_loop.run_metrics, "from_accumulators", "metrics")
    try:
        out = run(scenario, ctl, trace_every=trace_every)
    finally:
        timers.restore()
    st = SimpleNamespace(**replan_log(out.final_state), fallbacks=out.final_state.fallbacks)
    ms = np.asarray(st.solve_ms)
    lat = (out.trace["e_m"] - scenario.e_ref_m).to_numpy()
    n_periods = len(ms) + 1
    split = {key: 1e3 * v / n_periods for key, v in timers.s.items()}
    split["solver"] = float(ms.sum()) / n_periods  # inside the controller step
    split["loop"] = 1e3 * out.metrics["wall_time_s"] / n_periods - sum(
        split[k] for k in ("controller", "plant_period", "trace", "metrics"))
    split["all"] = 1e3 * out.metrics["wall_time_s"] / n_periods
    return {
        "status": out.status,
        "replans": int(len(ms)),
        "solve_ms": {
            "median": _pct(ms, 50), "p90": _pct(ms, 90), "p99": _pct(ms, 99),
            "max": float(ms.max()), "mean": float(ms.mean()),  # the mean sets campaign time
        },
        "split_ms_median": {
            "linearise": _pct(st.t_lin_ms, 50), "qp_update": _pct(st.t_upd_ms, 50),
            "osqp_solve": _pct(st.t_qp_ms, 50),
        },
        "split_ms_mean": {
            "linearise": float(np.mean(st.t_lin_ms)), "qp_update": float(np.mean(st.t_upd_ms)),
            "osqp_solve": float(np.mean(st.t_qp_ms)),
        },
        "split_ms_total": {
            "linearise": float(np.sum(st.t_lin_ms)), "qp_update": float(np.sum(st.t_upd_ms)),
            "osqp_solve": float(np.sum(st.t_qp_ms)), "all": float(ms.sum()),
        },
        "sqp_iters": {"mean": float(np.mean(st.sqp_iters)), "max": int(np.max(st.sqp_iters))},
        "osqp_iters": {
            "median": _pct(st.osqp_iters, 50), "p99": _pct(st.osqp_iters, 99),
            "mean": float(np.mean(st.osqp_iters)),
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
        "periods": n_periods,
        "period_split_ms": split,
    }


def _quality_spread(scenario) -> dict:
    """Default against tight over starts a round-off apart (``START_OFFSETS_M``): on ice the
    closed loop amplifies round-off into percent-level changes of one run's errors (module
    docstring), so the comparison is of the medians over the starts, each start's values kept."""
    from drifteval.control.mpc import MPCController, MPCParams
    from drifteval.sim.closed_loop import run

    per: dict[str, dict[str, list[float]]] = {}
    for label, options in (("default", {}), ("tight", TIGHT)):
        per[label] = {"rms_lat_err_m": [], "max_abs_lat_err_m": [], "max_abs_beta_deg": []}
        for offset in START_OFFSETS_M:
            sc = scenario.replace(s0_m=scenario.s0_m + offset)
            out = run(sc, MPCController(MPCParams(**options), sc.vehicle), trace_every=1)
            lat = (out.trace["e_m"] - sc.e_ref_m).to_numpy()
            per[label]["rms_lat_err_m"].append(float(np.sqrt(np.mean(lat**2))))
            per[label]["max_abs_lat_err_m"].append(out.metrics["max_abs_lat_err_m"])
            per[label]["max_abs_beta_deg"].append(out.metrics["max_abs_beta_deg"])
    med = {label: {k: float(np.median(v)) for k, v in d.items()} for label, d in per.items()}
    return {
        "start_offsets_m": list(START_OFFSETS_M), "runs": per, "median": med,
        "relative": {k: med["default"][k] / med["tight"][k] - 1.0
                     for k in ("rms_lat_err_m", "max_abs_lat_err_m")},
    }


def run_mpc_bench(speed_mps: float = 25.0, tight: bool = True, compile_times: bool = True,
                  s1: bool = True, vehicle: dict | None = None,
                  options: dict | None = None) -> dict:
    """``vehicle``: fields of the car to change (e.g. a steering rate limit, which the MPC then
    plans with); ``options``: MPC options of every run (the tight one's settings on top)."""
    from drifteval.control.mpc import MPCParams
    from drifteval.scenario.scenarios import make_scenario

    def scenario_of(kind: str, speed: float):
        sc = make_scenario(kind, speed)
        return sc.replace(vehicle=sc.vehicle.replace(**vehicle)) if vehicle else sc

    options = dict(options or {})
    scenario = scenario_of("s2", speed_mps)
    default = MPCParams(**options)
    result = {
        "scenario": "s2", "v_ref_mps": speed_mps,
        "osqp_eps": default.osqp_eps, "sqp_iters_per_replan": default.sqp_iters,
        "control_period_s": scenario.control_period_s,
        "vehicle": dict(vehicle or {}), "options": options,
    }
    # Every thread on one core, XLA's pool thread included, as in a campaign worker
    # (campaign.runner.pin_to_free_core): pinning only the calling thread left the pool thread
    # free to run on the other core, a machine the campaigns never see (an ESC batch measured
    # that way took 42 or 62-66 ms of CPU per run depending on the process, 42-44 pinned whole).
    with pinned_to_one_core():
        result["default"] = _closed_loop(scenario, **options)
        if tight:
            result["tight"] = {"settings": TIGHT, **_closed_loop(scenario, **{**options, **TIGHT})}
            result["default_vs_tight"] = _quality_spread(scenario)
        if s1:  # S1's curve at 32 m/s: the slowest replans of the paper's scenarios
            result["s1"] = _closed_loop(scenario_of("s1", S1_SPEED_MPS), trace_every=5,
                                        **options)
    if compile_times:
        result["compile"] = _compile_times()
    return result


def format_mpc_bench(d: dict) -> str:
    changed = ", ".join(f"{k}={v}" for k, v in {**d.get("vehicle", {}),
                                                 **d.get("options", {})}.items())
    lines = [f"MPC closed loop, S2 at {d['v_ref_mps']:g} m/s (paper ice patches), one core"
             + (f"; {changed}" if changed else "")]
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
            f"max {s['max']:.2f}  mean {s['mean']:.2f}",
            "    split (median ms): linearise {linearise:.2f}  qp update {qp_update:.2f}  "
            "osqp {osqp_solve:.2f}".format(**r["split_ms_median"])
            + "; (mean ms): {linearise:.2f}  {qp_update:.2f}  {osqp_solve:.2f}".format(
                **r["split_ms_mean"]),
            f"    SQP iters mean {r['sqp_iters']['mean']:.2f} (max {r['sqp_iters']['max']}); "
            f"OSQP iters median {r['osqp_iters']['median']:.0f} mean "
            f"{r['osqp_iters']['mean']:.1f} p99 {r['osqp_iters']['p99']:.0f}"
            f" max {r['osqp_iters']['max']}; capped QPs {r['qp_capped']}; "
            f"fallbacks {r['fallbacks']}",
            f"    quality: RMS lat err {r['rms_lat_err_m']:.4f} m, max {r['max_abs_lat_err_m']:.3f}"
            f" m, max |beta| {r['max_abs_beta_deg']:.1f} deg, min V {r['min_speed_mps']:.2f} m/s",
            f"    {r['sim_time_s']:.1f} s simulated in {r['wall_time_s']:.1f} s wall",
        ]
    if "default_vs_tight" in d:
        v = d["default_vs_tight"]
        runs = v["runs"]
        lines.append(
            f"  default vs tight, medians over starts {v['start_offsets_m']} m: RMS lat err "
            f"{100 * v['relative']['rms_lat_err_m']:+.1f}%, max lat err "
            f"{100 * v['relative']['max_abs_lat_err_m']:+.1f}% (bound: 2%)"
        )
        for label in ("default", "tight"):
            r = runs[label]
            rms = " ".join(f"{x:.4f}" for x in r["rms_lat_err_m"])
            peak = " ".join(f"{x:.3f}" for x in r["max_abs_lat_err_m"])
            beta = " ".join(f"{x:.1f}" for x in r["max_abs_beta_deg"])
            lines.append(f"    {label}: RMS {rms} m; max {peak} m; max |beta| {beta} deg")
    if "s1" in d:
        r = d["s1"]
        s = r["solve_ms"]
        lines.append(f"  S1 at {S1_SPEED_MPS:g} m/s: {r['replans']} replans, solve ms median "
                     f"{s['median']:.2f} p99 {s['p99']:.2f} mean {s['mean']:.2f}; OSQP iters "
                     f"median {r['osqp_iters']['median']:.0f} mean {r['osqp_iters']['mean']:.1f}, "
                     f"capped QPs {r['qp_capped']}; max lat err "
                     f"{r['max_abs_lat_err_m']:.3f} m, min V {r['min_speed_mps']:.2f} m/s")
    r = d["default"]
    sp = r["period_split_ms"]
    lines.append(
        "  per 20 ms period (default, ms): solver {solver:.3f} (controller step {controller:.3f}), "
        "plant period {plant_period:.3f}, trace {trace:.3f}, metrics {metrics:.3f}, loop "
        "{loop:.3f}; all {all:.3f}".format(**sp)
    )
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
