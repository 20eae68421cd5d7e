"""Plant benchmark: how fast the double-track plant runs, and what its JIT costs.

Two figures bound the cost of a closed-loop run apart from the controller:

1. **Throughput**: simulated seconds per wall second of ``sim.plant.advance`` called in 20 ms
   chunks (``n_steps=20`` at 1 ms), as the closed loop calls it, with the process pinned to one
   core (``os.sched_setaffinity`` on every thread; a campaign worker is pinned the same way,
   docs/design.md, "XLA's threads on a small machine"). Measured twice, median over the
   repeats each:

   - ``closed_loop``: every chunk reads the state back to the host and computes the next input
     in numpy (a lane-keeping and speed P-controller), then ramps to it (first-order hold):
     what the closed loop pays per chunk, less the controller's own cost;
   - ``device_only``: the same input sequence replayed with no host round trip, so the
     difference is Python dispatch and transfer, not plant arithmetic.

2. **The closed loop** (:func:`measure_closed_loop`): ``closed_loop.run`` of S2 with a
   host-side numpy controller (the loop around any Python controller: one jitted period per
   20 ms), the ESC run on the device (one compiled loop), and a full batch of ESC runs
   (``closed_loop.run_batch``), as CPU seconds per run and for Table I's 300.

3. **Friction by (s, e)** (:func:`measure_friction_read`): the cost of each wheel reading its
   friction at its own ``(s, e)`` (``plant.wheel_mu``, patches with a lateral extent) against
   its ``s`` alone (``plant.wheel_mu_by_s``, the reading before patches had one): the same
   device-only replay through ``plant.advance`` and a copy of it that reads by ``s`` (the
   program ``plant.advance`` compiled to before), the two timed in alternation, as the calling
   thread's CPU microseconds per 20 ms plant period (the closed loop's period; CPU time, as
   other processes sharing the core inflate wall time by more than the difference).

4. **JIT compile time** of ``plant.advance``, each in a fresh ``python -c`` subprocess (never a
   fork of a JAX process) pinned to one core, with ``DRIFTEVAL_JAX_CACHE`` set to a new, EMPTY
   temporary folder (``cold``) and then again with the folder the cold run filled (``warm``).
   Reported: the first call's wall time (trace, lower, compile or cache load, run), the import
   time, and the whole subprocess's wall time.

``run_plant_bench(seconds=20.0) -> dict``, ``format_plant_bench(d) -> str``;
``python -m drifteval.bench.plant [--json] [--seconds S] [--repeats N] [--split-mu]``
(``--split-mu``: only the friction-read comparison).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from functools import partial
from statistics import median

import numpy as np

from drifteval._jax import pinned_to_one_core

CHUNK_STEPS = 20  # plant steps per advance call: the closed loop's 20 ms at 1 ms
V_REF_MPS = 25.0  # scenario S2's desired speed (paper Sec. V-B)
LOOKAHEAD_GAIN_E = 0.05  # rad/m, lateral-error feedback of the bench's lane keeper
LOOKAHEAD_GAIN_THETA = 0.5  # rad/rad, heading-error feedback
SPEED_GAIN = 3000.0  # N m per m/s of speed error (total engine torque at the wheels)


# -- the workload --------------------------------------------------------------------------------


def bench_scenario():
    """``(params, road, env, x0)``: the paper road with scenario S2's three ice patches, the car
    in the right lane at s = 0 and 25 m/s, wheels rolling."""
    from drifteval._jax import jnp

    from drifteval.scenario.friction import FrictionMap, paper_s2_patches
    from drifteval.scenario.road import paper_road
    from drifteval.sim import plant as sim_plant
    from drifteval.vehicle import double_track, single_track
    from drifteval.vehicle.params import LC500

    road = paper_road()
    env = sim_plant.make_env(road, FrictionMap(patches=paper_s2_patches()))
    x_st = single_track.steady_state(LC500, V_REF_MPS, e=road.e_ref_m, s=0.0)
    X, Y = road.frenet_to_xy(0.0, road.e_ref_m)
    x0 = double_track.from_single_track(LC500, x_st, float(X), float(Y), float(road.heading(0.0)))
    return LC500, road, env, jnp.asarray(x0)


def _lane_keeping_input(p, road, x: np.ndarray) -> np.ndarray:
    """Plant input ``(6,)``: kinematic feedforward ``L kappa`` plus feedback on ``e`` and
    ``theta``; engine torque on the speed error. Simple and cheap, not a controller under test."""
    from drifteval.vehicle import double_track as dtk

    steer = (
        p.L * float(road.kappa(x[dtk.IS]))
        - LOOKAHEAD_GAIN_E * (x[dtk.IE] - road.e_ref_m)
        - LOOKAHEAD_GAIN_THETA * x[dtk.ITHETA]
    )
    tau = SPEED_GAIN * (V_REF_MPS - x[dtk.IVX]) + 600.0
    u = np.zeros(dtk.NU)
    u[0] = np.clip(steer, -p.delta_max, p.delta_max)
    u[1] = np.clip(tau, 0.0, p.tau_eng_max)
    return u


# -- throughput ------------------------------------------------------------------------------------


def measure_throughput(seconds: float = 20.0, repeats: int = 5, core: int | None = None) -> dict:
    """Simulated seconds per wall second of the plant in 20 ms chunks, pinned to one core."""
    from drifteval._jax import jax
    from drifteval._jax import jnp

    from drifteval.sim import plant as sim_plant
    from drifteval.vehicle import double_track as dtk

    p, road, env, x0 = bench_scenario()
    dt_s = sim_plant.DT_PLANT_S
    chunk_s = CHUNK_STEPS * dt_s
    n_chunks = int(round(seconds / chunk_s))
    if n_chunks < 1:
        raise ValueError(f"seconds must cover one {chunk_s * 1e3:g} ms chunk, got {seconds}")
    advance = sim_plant.advance

    u0 = jnp.asarray(_lane_keeping_input(p, road, np.asarray(x0)))
    advance(p, env, x0, u0, u0, CHUNK_STEPS).block_until_ready()  # compile outside the clock

    closed_wall, replay_wall = [], []
    inputs: list = []
    x_final = None
    with pinned_to_one_core(core) as pinned:
        for _ in range(repeats):
            x, u_prev, record = x0, u0, []
            t0 = time.perf_counter()
            for _ in range(n_chunks):
                u = jnp.asarray(_lane_keeping_input(p, road, np.asarray(x)))  # host round trip
                x = advance(p, env, x, u_prev, u, CHUNK_STEPS)
                record.append(u)
                u_prev = u
            x.block_until_ready()
            closed_wall.append(time.perf_counter() - t0)
            inputs, x_final = record, x
        for _ in range(repeats):
            x, u_prev = x0, u0
            t0 = time.perf_counter()
            for u in inputs:
                x = advance(p, env, x, u_prev, u, CHUNK_STEPS)
                u_prev = u
            x.block_until_ready()
            replay_wall.append(time.perf_counter() - t0)

    x_final = np.asarray(x_final)
    closed, replay = median(closed_wall), median(replay_wall)
    sim_s = n_chunks * chunk_s
    return {
        "simulated_s": sim_s,
        "n_chunks": n_chunks,
        "chunk_steps": CHUNK_STEPS,
        "dt_s": dt_s,
        "repeats": repeats,
        "pinned_core": pinned,
        "closed_loop": {
            "realtime_factor": sim_s / closed,
            "wall_s_median": closed,
            "wall_s_all": closed_wall,
            "ms_per_chunk": 1e3 * closed / n_chunks,
        },
        "device_only": {
            "realtime_factor": sim_s / replay,
            "wall_s_median": replay,
            "wall_s_all": replay_wall,
            "ms_per_chunk": 1e3 * replay / n_chunks,
        },
        "us_per_rk4_step": 1e6 * replay / (n_chunks * CHUNK_STEPS),
        "final_state_finite": bool(np.all(np.isfinite(x_final))),
        "final_s_m": float(x_final[dtk.IS]),
        "final_e_m": float(x_final[dtk.IE]),
        "jax_devices": [str(d) for d in jax.devices()],
    }


# -- friction by (s, e) against by s ---------------------------------------------------------------


def _advance_by_s():
    """``plant.advance`` with each wheel's friction read by its ``s`` alone
    (``plant.wheel_mu_by_s``): the same integrator, dynamics and chunking."""
    from drifteval._jax import jax

    from drifteval.sim import plant as sim_plant
    from drifteval.vehicle.integrators import rk4_foh

    @partial(jax.jit, static_argnames=("n_steps",))
    def advance(p, env, x, u_start, u_end, n_steps: int, dt_s: float = sim_plant.DT_PLANT_S):
        hold = partial(sim_plant.wheel_mu_by_s, p, env)
        return rk4_foh(sim_plant.rhs(p, env), x, u_start, u_end, dt_s, n_steps, hold)[0]

    return advance


def measure_friction_read(seconds: float = 20.0, repeats: int = 5, core: int | None = None) -> dict:
    """Microseconds per 20 ms plant period with the friction read per wheel by ``(s, e)``
    (``plant.advance``) and by ``s`` alone, pinned to one core: the bench scenario's lane-keeping
    inputs replayed on the device (no host round trip), the two variants back to back in each
    repeat so that load drifts hit both; medians of ``repeats``, and of the per-repeat
    difference and ratio (on a shared machine: short and many, e.g. 2 s and 51 repeats)."""
    from drifteval._jax import jnp

    from drifteval.sim import plant as sim_plant

    p, road, env, x0 = bench_scenario()
    chunk_s = CHUNK_STEPS * sim_plant.DT_PLANT_S
    n_chunks = int(round(seconds / chunk_s))
    if n_chunks < 1:
        raise ValueError(f"seconds must cover one {chunk_s * 1e3:g} ms chunk, got {seconds}")
    variants = {"by_s_e": sim_plant.advance, "by_s": _advance_by_s()}
    # The inputs: the lane keeper's, closing the loop once (as measure_throughput records them).
    u0 = jnp.asarray(_lane_keeping_input(p, road, np.asarray(x0)))
    x, u_prev, inputs = x0, u0, []
    for _ in range(n_chunks):
        u = jnp.asarray(_lane_keeping_input(p, road, np.asarray(x)))
        x = sim_plant.advance(p, env, x, u_prev, u, CHUNK_STEPS)
        inputs.append(u)
        u_prev = u

    def replay(advance):
        x, u_prev = x0, u0
        for u in inputs:
            x = advance(p, env, x, u_prev, u, CHUNK_STEPS)
            u_prev = u
        return x.block_until_ready()

    finals = {name: np.asarray(replay(fn)) for name, fn in variants.items()}  # compile, warm up
    walls: dict[str, list[float]] = {name: [] for name in variants}
    cpus: dict[str, list[float]] = {name: [] for name in variants}
    with pinned_to_one_core(core) as pinned:
        for _ in range(repeats):
            for name, fn in variants.items():
                c0, t0 = time.thread_time(), time.perf_counter()
                replay(fn)
                walls[name].append(time.perf_counter() - t0)
                cpus[name].append(time.thread_time() - c0)
    # The thread's CPU time: XLA runs these small programs on the calling thread (drifteval._jax),
    # so it is the plant's cost without the time another process held the core.
    us = {name: 1e6 * median(c) / n_chunks for name, c in cpus.items()}
    us_wall = {name: 1e6 * median(w) / n_chunks for name, w in walls.items()}
    # paired: each repeat's two replays ran back to back, so a load change hits both alike
    pairs = list(zip(cpus["by_s_e"], cpus["by_s"]))
    return {
        "pinned_core": pinned,
        "repeats": repeats,
        "n_periods": n_chunks,
        "period_steps": CHUNK_STEPS,
        "us_per_period": us,
        "us_per_period_all": {name: [1e6 * t / n_chunks for t in c] for name, c in cpus.items()},
        "wall_us_per_period": us_wall,
        "extra_us_per_period": 1e6 * median(a - b for a, b in pairs) / n_chunks,
        "ratio": median(a / b for a, b in pairs),
        # full-width patches: reading by (s, e) must not change a bit of the result
        "same_final_state": bool(np.array_equal(finals["by_s_e"], finals["by_s"])),
    }


def format_friction_read(f: dict) -> str:
    core = "unpinned" if f["pinned_core"] is None else f"pinned to core {f['pinned_core']}"
    by_se, by_s = f["us_per_period"]["by_s_e"], f["us_per_period"]["by_s"]
    wall = f["wall_us_per_period"]
    return (
        f"friction by (s, e): {by_se:.1f} us per period vs {by_s:.1f} by s (paired: "
        f"{f['extra_us_per_period']:+.1f} us, x{f['ratio']:.3f}; CPU time of {f['period_steps']} "
        f"RK4 steps, wall {wall['by_s_e']:.1f} vs {wall['by_s']:.1f} us; {f['n_periods']} "
        f"periods, median of {f['repeats']}, {core}; same final state: {f['same_final_state']})"
    )


# -- the closed loop and the ESC ------------------------------------------------------------------


class LaneKeeper:
    """The bench's numpy lane keeper as a host-side controller (the protocol of
    :mod:`drifteval.control.base`): what the closed loop costs around a trivial controller."""

    name = "bench-lane-keeper"

    def __init__(self, scenario) -> None:
        self.p, self.road = scenario.vehicle, scenario.road

    def init(self, scenario):
        return None

    def step(self, state, meas):
        from drifteval.control.base import Command

        u = _lane_keeping_input(self.p, self.road, meas.x_plant)
        return Command(np.asarray(meas.u_applied, dtype=float), u), state, {}

    def summary(self, state):
        return {}


def measure_closed_loop(repeats: int = 5, core: int | None = None) -> dict:
    """Wall times, pinned to one core, median of ``repeats`` (compiled outside the clock):

    - ``host_loop``: :func:`drifteval.sim.closed_loop.run` of S2 (paper patches, 800 m at
      25 m/s) with the bench's numpy lane keeper, a host-side controller: one jitted period
      per 20 ms (plant, stop tests, running metrics) plus the host glue and the trace;
    - ``esc_run``: the same scenario with the ESC, which runs on the device (one compiled loop);
    - ``esc_batch``: :func:`drifteval.sim.closed_loop.run_batch` of one full batch of ESC runs
      (``BATCH_LANES`` random ice sets at 25 m/s), CPU seconds per run and for 300 runs.
    """
    from drifteval.scenario.friction import IcePatch
    from drifteval.scenario.scenarios import make_scenario
    from drifteval.sim import closed_loop

    scenario = make_scenario("s2", V_REF_MPS)
    rng = np.random.default_rng(2025)
    batch = [
        make_scenario("s2", V_REF_MPS, patches=tuple(
            IcePatch(axle, start, float(rng.uniform(5.0, 15.0)))
            for axle, start in (("front", 147.0), ("rear", 415.0), ("both", 600.0))))
        for _ in range(closed_loop.BATCH_LANES)
    ]
    host = LaneKeeper(scenario)

    def timed(fn):
        fn()  # compile
        walls = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            out = fn()
            walls.append(time.perf_counter() - t0)
        return median(walls), walls, out

    with pinned_to_one_core(core) as pinned:
        host_s, host_all, host_out = timed(lambda: closed_loop.run(scenario, host))
        esc_s, esc_all, esc_out = timed(lambda: closed_loop.run(scenario, "esc"))
        batch_s, batch_all, _ = timed(lambda: closed_loop.run_batch(batch, "esc"))
    sim_host = host_out.metrics["sim_time_s"]
    per_run = batch_s / len(batch)
    return {
        "pinned_core": pinned,
        "repeats": repeats,
        "host_loop": {
            "sim_time_s": sim_host, "wall_s_median": host_s, "wall_s_all": host_all,
            "realtime_factor": sim_host / host_s,
            "ms_per_period": 1e3 * host_s / (sim_host / scenario.control_period_s),
        },
        "esc_run": {
            "sim_time_s": esc_out.metrics["sim_time_s"], "wall_s_median": esc_s,
            "wall_s_all": esc_all, "realtime_factor": esc_out.metrics["sim_time_s"] / esc_s,
        },
        "esc_batch": {"runs": len(batch), "wall_s_median": batch_s, "wall_s_all": batch_all,
                      "cpu_s_per_run": per_run, "cpu_s_300_runs": 300 * per_run},
    }


# -- compile time ----------------------------------------------------------------------------------

_COMPILE_SCRIPT = r"""
import json, os, sys, time
t_start = time.perf_counter()
core = int(sys.argv[1])
if core >= 0:
    os.sched_setaffinity(0, {core})  # before JAX starts any thread: all of them inherit it
import drifteval
from drifteval.bench.plant import CHUNK_STEPS, bench_scenario, _lane_keeping_input
from drifteval.sim import plant
p, road, env, x0 = bench_scenario()
import numpy as np
u = jnp.asarray(_lane_keeping_input(p, road, np.asarray(x0)))
jax.block_until_ready((env, x0, u))
t_import = time.perf_counter()
plant.advance(p, env, x0, u, u, CHUNK_STEPS).block_until_ready()
t_first = time.perf_counter()
plant.advance(p, env, x0, u, u, CHUNK_STEPS).block_until_ready()
t_second = time.perf_counter()
print(json.dumps({
    "import_and_setup_s": t_import - t_start,
    "first_call_s": t_first - t_import,
    "second_call_ms": 1e3 * (t_second - t_first),
    "in_process_s": t_second - t_start,
    "cache_dir": str(drifteval._jax.cache_dir()),
}))
"""


def _compile_run(cache_dir: str, core: int) -> dict:
    env = dict(os.environ, DRIFTEVAL_JAX_CACHE=cache_dir)
    t0 = time.perf_counter()
    proc = subprocess.run(
        [sys.executable, "-c", _COMPILE_SCRIPT, str(core)],
        env=env,
        capture_output=True,
        text=True,
        check=False,
    )
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"compile-time subprocess failed ({proc.returncode}):\n{proc.stderr}")
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    if os.path.realpath(out["cache_dir"]) != os.path.realpath(cache_dir):
        raise RuntimeError(f"subprocess used cache {out['cache_dir']}, not {cache_dir}")
    out["subprocess_wall_s"] = wall
    return out


def _cache_files(path: str) -> int:
    return sum(len(files) for _, _, files in os.walk(path))


def measure_compile(core: int | None = None) -> dict:
    """Cold (empty cache) and warm (the same cache, filled) first-call times of plant.advance."""
    if core is None:
        core = min(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else -1
    with tempfile.TemporaryDirectory(prefix="drifteval-jax-cache-") as cache:
        assert _cache_files(cache) == 0
        cold = _compile_run(cache, core)
        n_files = _cache_files(cache)
        warm = _compile_run(cache, core)
    return {"pinned_core": core if core >= 0 else None, "cold": cold, "warm": warm,
            "cache_files_after_cold": n_files}


# -- the whole bench -------------------------------------------------------------------------------


def run_plant_bench(seconds: float = 20.0, repeats: int = 5) -> dict:
    """Throughput (``seconds`` simulated per repeat, median of ``repeats``) and compile times."""
    from drifteval._jax import jax

    import drifteval

    return {
        "bench": "plant",
        "drifteval_version": drifteval.__version__,
        "jax_version": jax.__version__,
        "python": platform.python_version(),
        "machine": platform.machine(),
        "cpus_allowed": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "load_avg_1min": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
        "throughput": measure_throughput(seconds=seconds, repeats=repeats),
        "closed_loop": measure_closed_loop(repeats=repeats),
        "friction_read": measure_friction_read(seconds=seconds, repeats=repeats),
        "compile": measure_compile(),
    }


def format_plant_bench(d: dict) -> str:
    t, c = d["throughput"], d["compile"]
    cl, dev = t["closed_loop"], t["device_only"]
    core = "unpinned" if t["pinned_core"] is None else f"pinned to core {t['pinned_core']}"
    lines = [
        f"plant bench (jax {d['jax_version']}, python {d['python']}, {d['machine']}, "
        f"{d['cpus_allowed']} cpus allowed, load {d['load_avg_1min']:.2f})",
        f"throughput: {t['simulated_s']:g} s simulated in {t['n_chunks']} chunks of "
        f"{t['chunk_steps']} x {t['dt_s'] * 1e3:g} ms RK4, median of {t['repeats']}, {core}",
        f"  closed loop (state to host, numpy input, FOH): {cl['realtime_factor']:7.1f} x real "
        f"time  ({cl['ms_per_chunk']:.3f} ms per 20 ms chunk)",
        f"  device only (same inputs, no host round trip): {dev['realtime_factor']:7.1f} x real "
        f"time  ({dev['ms_per_chunk']:.3f} ms per chunk, {t['us_per_rk4_step']:.1f} us per "
        f"RK4 step)",
        f"  final state finite: {t['final_state_finite']}, s = {t['final_s_m']:.1f} m, "
        f"e = {t['final_e_m']:.2f} m",
    ]
    if "closed_loop" in d:
        h, e, b = (d["closed_loop"][k] for k in ("host_loop", "esc_run", "esc_batch"))
        lines += [
            "closed loop, S2 800 m at 25 m/s (paper patches), median of "
            f"{d['closed_loop']['repeats']}:",
            f"  host-side controller (numpy lane keeper): {h['realtime_factor']:7.1f} x real time "
            f"({h['ms_per_period']:.3f} ms per 20 ms period, plant + loop + metrics + trace)",
            f"  ESC run on the device: {e['wall_s_median']:.3f} s ({e['realtime_factor']:.0f} x "
            "real time)",
            f"  ESC batch of {b['runs']}: {b['wall_s_median']:.2f} s, {b['cpu_s_per_run']:.3f} s "
            f"CPU per run, {b['cpu_s_300_runs']:.1f} s for 300 runs",
        ]
    if "friction_read" in d:
        lines.append(format_friction_read(d["friction_read"]))
    lines += [
        "JIT of plant.advance (fresh subprocess, "
        + ("unpinned" if c["pinned_core"] is None else f"pinned to core {c['pinned_core']}")
        + "):",
    ]
    for name, label in (("cold", "cold (empty cache)"), ("warm", "warm (cache filled)")):
        r = c[name]
        lines.append(
            f"  {label:20s} first call {r['first_call_s']:6.2f} s, import+setup "
            f"{r['import_and_setup_s']:5.2f} s, subprocess wall {r['subprocess_wall_s']:5.2f} s, "
            f"next call {r['second_call_ms']:.2f} ms"
        )
    lines.append(f"  cache files written by the cold run: {c['cache_files_after_cold']}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m drifteval.bench.plant",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--json", action="store_true", help="print the result as JSON")
    parser.add_argument("--seconds", type=float, default=20.0,
                        help="simulated seconds per throughput repeat (default 20)")
    parser.add_argument("--repeats", type=int, default=5, help="throughput repeats (default 5)")
    parser.add_argument("--split-mu", action="store_true",
                        help="only the friction read by (s, e) against by s")
    args = parser.parse_args(argv)
    if not args.seconds > 0 or args.repeats < 1:
        parser.error("--seconds must be > 0 and --repeats >= 1")
    if args.split_mu:
        f = measure_friction_read(seconds=args.seconds, repeats=args.repeats)
        print(json.dumps(f, indent=2) if args.json else format_friction_read(f))
        return 0
    d = run_plant_bench(seconds=args.seconds, repeats=args.repeats)
    print(json.dumps(d, indent=2) if args.json else format_plant_bench(d))
    return 0


if __name__ == "__main__":
    sys.exit(main())
