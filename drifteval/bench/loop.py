"""``drifteval bench loop``: what the real loop (latency, jitter, sensing, actuators) costs.

Pinned to one core (every thread, as a campaign worker), compiled outside the clock, the
conditions alternated ``repeats`` times in one process so both meet the same machine:

- ``mpc``: S2 at 25 m/s with the paper's patches, the MPC in an ideal loop and with 20 ms of
  latency (compensated) plus the study's sensor noise (``campaigns/real-loop.toml``): CPU ms per
  control period all in, and the solver's own median replan (the noise makes the QPs work
  harder: physics, not the loop's cost);
- ``host``: the same run with the bench's numpy lane keeper (no solver): the loop's own cost per
  period (command queue, noise draws, the consistent noisy state);
- ``esc``: one full batch of ESC runs on the device, CPU ms per run and control period;
- ``prediction``: the MPC's latency prediction alone, ms per call.
"""

from __future__ import annotations

import time
from statistics import median

from drifteval._jax import pinned_to_one_core

NOISE = {"beta_deg": 0.3, "dphi_deg": 0.3, "r_radps": 0.005, "V_mps": 0.05, "e_m": 0.03,
         "s_m": 0.05, "omega_radps": 0.2}  # campaigns/real-loop.toml
LATENCY_S = 0.02


def run_loop_bench(repeats: int = 3, core: int | None = None) -> dict:
    from drifteval.bench.plant import LaneKeeper
    from drifteval.scenario.loop import LoopConfig
    from drifteval.scenario.scenarios import make_scenario
    from drifteval.sim import closed_loop

    real = LoopConfig(latency_s=LATENCY_S, noise=NOISE, seed=1)
    conditions = {"ideal": None, "latency+noise": real}
    out: dict = {"repeats": repeats, "latency_s": LATENCY_S, "noise": NOISE}

    def per_period(outcome, cpu_s):
        return 1e3 * cpu_s / (outcome.metrics["sim_time_s"] / 0.02)

    with pinned_to_one_core(core) as pinned:
        out["pinned_core"] = pinned
        for what in ("mpc", "host", "esc"):
            samples: dict[str, list] = {name: [] for name in conditions}
            solve: dict[str, list] = {name: [] for name in conditions}
            for rep in range(repeats + 1):  # the first round compiles
                for name, loop in conditions.items():
                    sc = make_scenario("s2", 25.0, loop=loop)
                    if what == "esc":
                        lanes = [sc if loop is None else sc.replace(loop=LoopConfig(
                            latency_s=LATENCY_S, noise=NOISE, seed=i))
                            for i in range(closed_loop.BATCH_LANES)]
                        t0 = time.process_time()
                        outs = closed_loop.run_batch(lanes, "esc")
                        cpu = time.process_time() - t0
                        periods = sum(o.metrics["sim_time_s"] for o in outs) / 0.02
                        value = 1e3 * cpu / periods
                    else:
                        ctrl = "mpc" if what == "mpc" else LaneKeeper(sc)
                        t0 = time.process_time()
                        o = closed_loop.run(sc, ctrl)
                        value = per_period(o, time.process_time() - t0)
                        if what == "mpc":
                            solve[name].append(o.metrics["mpc_solve_ms_median"])
                    if rep:
                        samples[name].append(value)
            entry = {name: {"ms_per_period_median": median(v), "all": v}
                     for name, v in samples.items()}
            ideal, real_ms = (entry[n]["ms_per_period_median"] for n in conditions)
            entry["ratio"] = real_ms / ideal
            if what == "mpc":
                for name in conditions:
                    entry[name]["replan_ms_median"] = median(solve[name][1:])
            out[what] = entry
        out["prediction"] = _prediction_ms()
    return out


def _prediction_ms(calls: int = 500) -> float:
    import numpy as np

    from drifteval.control.mpc import latency
    from drifteval.control.mpc.controller import get_ocp
    from drifteval.control.mpc.params import MPCParams
    from drifteval.scenario.loop import LoopConfig
    from drifteval.scenario.road import paper_road
    from drifteval.vehicle.params import LC500

    road = paper_road()
    ocp = get_ocp(LC500, MPCParams(), road.knots_s, road.knots_kappa)
    u0 = np.array([0.0, 300.0, 0.0, 0.0, 0.0, 0.0])
    comp = latency.make(LoopConfig(latency_s=LATENCY_S), True, 20, u0)
    x = np.array([0.0, 0.0, 25.0, 0.0, 67.9, 67.9, 100.0, 0.0, -1.85])
    model = latency.model_of(ocp)
    latency.predict(comp, model, x, u0, 5)
    t0 = time.perf_counter()
    for _ in range(calls):
        latency.predict(comp, model, x, u0, 5)
    return 1e3 * (time.perf_counter() - t0) / calls


def format_loop_bench(d: dict) -> str:
    lines = [f"the real loop's cost ({d['latency_s'] * 1e3:g} ms latency + sensor noise against "
             f"the ideal loop), CPU per control period, median of {d['repeats']}, core "
             f"{d['pinned_core']}:"]
    names = {"mpc": "MPC run, S2 25 m/s", "host": "host loop, numpy lane keeper",
             "esc": "ESC, one device batch"}
    for key, label in names.items():
        e = d[key]
        lines.append(f"  {label:30} ideal {e['ideal']['ms_per_period_median']:.4f} ms, with the "
                     f"loop {e['latency+noise']['ms_per_period_median']:.4f} ms "
                     f"(x{e['ratio']:.3f})")
    m = d["mpc"]
    lines.append(f"  MPC median replan: ideal {m['ideal']['replan_ms_median']:.3f} ms, with the "
                 f"loop {m['latency+noise']['replan_ms_median']:.3f} ms (noisier QPs)")
    lines.append(f"  latency prediction: {d['prediction']:.3f} ms per replan")
    return "\n".join(lines)
