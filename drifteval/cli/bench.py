"""``drifteval bench plant | mpc | qp | loop | store | startup``: thin wrappers of
:mod:`drifteval.bench`."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Literal, Optional

import typer

from drifteval.cli._common import App, bad_input, fail
from drifteval.cli._inputs import JsonOpt, KeyValue, as_dict, ending_in, key_value, writing

app = App(help="Benchmarks of this machine: plant throughput, MPC real-time performance, the "
               "campaign store at scale (measured, never asserted; quote medians from one run).")


@app.command("plant")
def bench_plant_cmd(
    as_json: JsonOpt = False,
    seconds: Annotated[float, typer.Option(metavar="S", min=0.1, help="Simulated seconds per repeat.")] = 20.0,
) -> None:
    """Plant throughput (simulated s per wall s, one core) and JIT compile time, cold and cached."""
    from drifteval.bench.plant import format_plant_bench, run_plant_bench

    d = run_plant_bench(seconds=seconds)
    typer.echo(json.dumps(d, indent=2) if as_json else format_plant_bench(d))


@app.command("mpc")
def bench_mpc_cmd(
    as_json: JsonOpt = False,
    speed: Annotated[float, typer.Option(
        metavar="M/S", min=1.0, max=40.0, help="V_ref of the S2 run.")] = 25.0,
    tight: Annotated[bool, typer.Option(
        help="Also run the tight-tolerance reference (eps 1e-6, 8 SQP iterations).")] = True,
    s1: Annotated[bool, typer.Option(
        help="Also run S1, the slowest replans of Table I's scenarios.")] = True,
    compile_times: Annotated[bool, typer.Option(
        help="Also measure fresh-process start-up with an empty and a filled JAX cache.")] = True,
    vehicle: Annotated[Optional[list[KeyValue]], typer.Option(
        "--vehicle", metavar="FIELD=VALUE", parser=key_value, help="Change a field of the car "
        "(repeatable), e.g. --vehicle steer_rate_limit_radps=0.6 (the MPC plans with it).")] = None,
    option: Annotated[Optional[list[KeyValue]], typer.Option(
        "--option", metavar="KEY=VALUE", parser=key_value, help="An MPC option of every run "
        "(repeatable), e.g. --option plan_steer_rate=false.")] = None,
) -> None:
    """MPC closed loop on S2: solve times per replan and where the time goes.

    Median, p90, p99 and max solve time, SQP and OSQP iterations, the split of each control
    period, solution quality against a tight solve, compile time."""
    from drifteval.bench.mpc import format_mpc_bench, run_mpc_bench
    from drifteval.cli._inputs import number_or_text
    from drifteval.control.mpc.params import OPTIONS
    from drifteval.control.options import OptionError
    from drifteval.vehicle.params import VehicleParamError, check_field

    declared = {o.name: o for o in OPTIONS}
    with bad_input("--vehicle", VehicleParamError):
        car = {k: check_field(k, number_or_text(v)) for k, v in as_dict("--vehicle", vehicle).items()}
    with bad_input("--option", OptionError):
        opts = {}
        for k, v in as_dict("--option", option).items():
            if k not in declared:
                fail("--option", f"{k} is not an MPC option; allowed: {', '.join(declared)}")
            opts[k] = declared[k].parse(v)
    d = run_mpc_bench(speed_mps=speed, tight=tight, compile_times=compile_times, s1=s1,
                      vehicle=car, options=opts)
    typer.echo(json.dumps(d, indent=2) if as_json else format_mpc_bench(d))


@app.command("qp")
def bench_qp_cmd(
    as_json: JsonOpt = False,
    scenario: Annotated[Optional[Literal["s1", "s2"]], typer.Option(
        help="The recorded run: s1 (curves on snow) or s2 (the paper's ice patches); default "
        "s2.")] = None,
    speed: Annotated[Optional[float], typer.Option(
        metavar="M/S", help="V_ref of the recorded run (default 25).")] = None,
    distance: Annotated[Optional[float], typer.Option(
        metavar="M", help="Length of the recorded run (default: the scenario's, 800 m); S2's "
        "first ice patch starts at 147 m.")] = None,
    record: Annotated[Optional[Path], typer.Option(
        metavar="FILE.npz", parser=ending_in(".npz"),
        help="Also save the recording to this compressed .npz file.")] = None,
    from_file: Annotated[Optional[Path], typer.Option(
        "--from", metavar="FILE.npz", help="Replay a recording saved with --record instead of "
        "running the closed loop.")] = None,
    reps: Annotated[int, typer.Option(
        metavar="N", min=1, help="Passes over the QPs; each QP's time is their median.")] = 3,
    osqp_setting: Annotated[Optional[list[KeyValue]], typer.Option(
        "--osqp", metavar="KEY=VALUE", parser=key_value, help="Replay the QPs once more with "
        "this OSQP setting replacing the run's (repeatable), as a second route, e.g. --osqp "
        "max_iter=200 --osqp eps_abs=1e-4.")] = None,
) -> None:
    """The MPC's QPs, recorded in one closed-loop run and replayed: time and accuracy per QP.

    Records every QP that the SQP hands to OSQP during one MPC run (the run itself unchanged),
    replays them with the run's OSQP settings as the SQP solves them (update, warm start, solve;
    one core, median over the passes) and solves each one alone with OSQP at eps 1e-10 with
    polishing as the reference. Prints ms per QP (median, p90, p99, max), iterations, QPs at the
    iteration cap, and the largest primal difference (in the QP's scaled units) and relative
    cost difference to the reference."""
    from drifteval.bench.qp import (RecordingError, build_run, format_qp_bench, load,
                                    route_settings, run_qp_bench)
    from drifteval.scenario.scenarios import ScenarioError

    with bad_input("--osqp", ValueError):
        osqp_settings = route_settings(as_dict("--osqp", osqp_setting))
    recording = None
    if from_file is not None:
        given = {"--scenario": scenario, "--speed": speed, "--distance": distance,
                 "--record": record}
        for option, value in given.items():
            if value is not None:
                fail(option, "cannot be combined with --from (the recording fixes the run)")
        with bad_input("--from", RecordingError):
            recording = load(from_file)
    else:
        scenario, speed = scenario or "s2", 25.0 if speed is None else speed
        try:  # bad values as the option's error, before the run
            build_run(scenario, speed, distance)
        except ScenarioError as err:
            option = {"v_ref_mps": "--speed", "distance_m": "--distance"}.get(err.field)
            fail(option or "--scenario", str(err))
    run = dict(scenario=scenario, speed_mps=speed, distance_m=distance, reps=reps,
               record_path=record, from_path=from_file, recording=recording,
               osqp_settings=osqp_settings or None)
    if record is not None:
        with writing("--record", record):
            d = run_qp_bench(**run)
    else:
        d = run_qp_bench(**run)
    typer.echo(json.dumps(d, indent=2) if as_json else format_qp_bench(d))


@app.command("startup")
def bench_startup_cmd(
    as_json: JsonOpt = False,
    repeats: Annotated[int, typer.Option(metavar="N", min=1, help="Warm rounds (fresh "
                                         "processes each).")] = 3,
    cold: Annotated[bool, typer.Option(help="Also one round with an empty JAX cache.")] = True,
) -> None:
    """The fixed cost around the runs: imports, a process's first MPC run against its second,
    simulate's process against its run, a 12-run campaign's wall time; warm and cold cache."""
    from drifteval.bench.startup import format_startup_bench, run_startup_bench

    d = run_startup_bench(repeats=repeats, cold=cold)
    typer.echo(json.dumps(d, indent=2) if as_json else format_startup_bench(d))


@app.command("loop")
def bench_loop_cmd(
    as_json: JsonOpt = False,
    repeats: Annotated[int, typer.Option(metavar="N", min=1, help="Rounds of each condition.")] = 3,
) -> None:
    """What the real loop costs per control period: the MPC, a host loop and the ESC's batch
    with 20 ms latency and sensor noise against the ideal loop, and the MPC's prediction."""
    from drifteval.bench.loop import format_loop_bench, run_loop_bench

    d = run_loop_bench(repeats=repeats)
    typer.echo(json.dumps(d, indent=2) if as_json else format_loop_bench(d))


@app.command("store")
def bench_store_cmd(
    n_runs: Annotated[int, typer.Argument(metavar="N", min=1, help="Fake runs to write.")] = 100_000,
    as_json: JsonOpt = False,
    dry_run_runs: Annotated[int, typer.Option(
        "--dry-run-runs", metavar="M", min=0,
        help="Also time 'run --dry-run' of a spec of M runs (0: skip).")] = 1_000_000,
    folder: Annotated[Optional[Path], typer.Option(
        "--dir", metavar="DIR", help="Work folder (kept); default: a temporary one.")] = None,
) -> None:
    """The campaign store at scale: N fake rows through the real store code, then timed table,
    status, a resume check and a dry run."""
    from drifteval.bench.store import format_store_bench, run_store_bench

    d = run_store_bench(n_runs, folder=folder, dry_run_runs=dry_run_runs)
    typer.echo(json.dumps(d, indent=2) if as_json else format_store_bench(d))
