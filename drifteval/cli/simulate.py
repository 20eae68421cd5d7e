"""``drifteval simulate``, ``road``, ``demo``: one closed-loop run, the road, the smoke campaign.

The scenario comes from :func:`drifteval.scenario.options.scenario_from_options`, whose errors
name the field that was wrong; :data:`FIELD_OPTIONS` turns it into the option to blame. Help
texts take their numbers from the scenario and friction modules.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Annotated, Any, Literal, Optional

import typer

from drifteval.cli._common import App, bad_input, fail
from drifteval.cli._inputs import (BELIEF_HELP, KeyValue, RoadFileOpt, RoadPresetOpt, as_dict,
                                   believed_scenario, controller_options, ending_in, figure_path,
                                   key_value, number_or_text, road_or_fail, writing)
from drifteval.cli._simulate_output import print_run
from drifteval.scenario import friction, scenarios
from drifteval.scenario import loop as loop_config
from drifteval.scenario.scenarios import OtherVehicle, Scenario
from drifteval.vehicle import params as vehicle_params

app = App()

ScenarioKind = Literal[scenarios.KINDS]
V_REF = scenarios.DEFAULT_V_REF_MPS
DEFAULTS = {f.name: f.default for f in dataclasses.fields(Scenario)}
CONTROL_MS = DEFAULTS["control_period_s"] * 1e3
SCENARIO_HELP = (
    f"s1: too fast for the curves on snow, V_ref {V_REF['s1']:g} m/s; s2: ice patches, V_ref "
    f"{V_REF['s2']:g} m/s; s3: an oncoming car slides on ice into the ego lane, V_ref "
    f"{V_REF['s3']:g} m/s, {scenarios.S3_DISTANCE_M:g} m from s = {scenarios.S3_EGO_S0_M:g} m.")
PAPER_S2 = ", ".join(f"{axle}:{start:g}:{friction.PAPER_S2_LENGTH_M:g}"
                     for axle, start in friction.PAPER_S2_STARTS_M)
IceOpt = Annotated[Optional[list[str]], typer.Option(
    "--ice", metavar="AXLE:START:LEN", help=f"Ice patch {friction.SPEC_FORMAT}; MU defaults to "
    f"{friction.ICE_MU:g}. Repeat for several patches. Any --ice replaces the scenario's patches "
    f"(S2: {PAPER_S2}).")]

# The oncoming car's options (S3): option -> (OtherVehicle field, metavar, what it sets).
OTHER_OPTIONS = {
    "--other-speed": ("v0_mps", "M/S", "the oncoming car's speed (also its set speed)"),
    "--other-encounter-s": ("encounter_s_m", "M", "where both cars would meet at their "
                            "initial speeds; sets the oncoming car's start"),
    "--other-ice-s": ("ice_s_m", "M", "s where the oncoming car reaches its ice patch (both "
                      "axles, in its lane only)"),
    "--other-ice-length": ("ice_length_m", "M", "length of that patch"),
    "--other-delay": ("reaction_delay_s", "S", "the other driver's reaction time from both "
                      "axles on ice to the panic"),
    "--other-brake": ("brake_level", "FRAC", "panic brake torque as a fraction of the brake "
                      "limits, 0-1, no ABS"),
    "--other-steer-gain": ("steer_gain_radpm", "RAD/M", "panic steering back toward its lane, "
                           "rad per m of lateral offset"),
}
FIELD_OPTIONS = {"kind": "--scenario", "v_ref_mps": "--speed", "friction": "--ice",
                 "friction.patches": "--ice", "friction.base_mu": "--base-mu",
                 "friction.ice_mu": "--ice-mu",
                 **{f"other.{field}": opt for opt, (field, _, _) in OTHER_OPTIONS.items()},
                 "loop.latency_s": "--latency", "loop.jitter_s": "--jitter", "loop.seed": "--loop-seed",
                 "loop": "--latency"}
CHANNEL_LIST = ", ".join(loop_config.CHANNELS)

# The real loop's options (the ideal loop without any): latency, jitter, sensor noise and bias.
LatencyOpt = Annotated[Optional[float], typer.Option(
    "--latency", metavar="S", help="Loop latency: the command computed from the measurement "
    "at t acts from t + S (a whole number of 1 ms plant steps, below 1 s; default 0). "
    "The MPC compensates it unless --option compensate_latency=false.")]
JitterOpt = Annotated[Optional[str], typer.Option(
    "--jitter", metavar="DIST", help="Extra delay per control step: uniform:LOW:HIGH or "
    "normal:MEAN:SD in seconds (a normal is clipped at 0), drawn from --loop-seed.")]
NoiseOpt = Annotated[Optional[list[KeyValue]], typer.Option(
    "--noise", metavar="CHANNEL=SD", parser=key_value, help=f"Gaussian sensor noise on a "
    f"measured channel (repeatable), the standard deviation in the channel's unit; channels: "
    f"{CHANNEL_LIST}. E.g. --noise beta_deg=0.3 --noise e_m=0.03.")]
BiasOpt = Annotated[Optional[list[KeyValue]], typer.Option(
    "--bias", metavar="CHANNEL=VALUE", parser=key_value, help="A constant sensor offset on "
    "a measured channel (repeatable), same channels and units as --noise.")]


def _other(option: str) -> Any:
    field, metavar, text = OTHER_OPTIONS[option]
    default = next(f.default for f in dataclasses.fields(OtherVehicle) if f.name == field)
    return typer.Option(option, metavar=metavar, help=f"The oncoming car (S3's; in S1 or S2 "
                        f"one of these puts it on the road): {text} (default {default:g}).")


def scenario_or_fail(kind: str, **options: Any) -> Scenario:
    """:func:`scenario_from_options`, its errors as bad input of the option they concern."""
    from drifteval.scenario.options import scenario_from_options

    from drifteval.campaign.spec.types import MAX_TIME_S

    try:
        scen = scenario_from_options(kind, **options)
    except vehicle_params.VehicleParamError as err:
        fail("--vehicle-preset" if err.field == "preset" else "--vehicle", str(err))
    except scenarios.ScenarioError as err:
        option = FIELD_OPTIONS.get(err.field)
        if option is None and err.field.startswith(("loop.noise", "loop.bias")):
            option = "--" + err.field.split(".")[1]
        fail(option or ("--road" if err.field == "road" else "--scenario"), str(err))
    if scen.max_time_s is None and scen.time_limit_s > MAX_TIME_S:  # as a spec's check says
        fail("--speed", f"is too slow for a run of {scen.distance_m:g} m: it would last up to "
             f"max(60 s, 4 x {scen.distance_m:g} m / speed) = {scen.time_limit_s:g} s, more than "
             f"a run may ({MAX_TIME_S:g} s of simulated time); give at least "
             f"{4.0 * scen.distance_m / MAX_TIME_S:.3g} m/s, got {scen.v_ref_mps:g}")
    return scen


SIMULATE_HELP = f"""Simulate one closed-loop run and print its metrics.

Exit code 0 when the run's status is ok, 3 when it is not (diverged, error, solver_failed), 2 for
bad input. S1 and S2 run {DEFAULTS['distance_m']:g} m, S3 {scenarios.S3_DISTANCE_M:g} m; a run
stops at |e| > {DEFAULTS['abort_lat_err_m']:g} m or, in S3, at a collision.

Lateral errors are |e - e_ref| of the centre of mass from the centre of the right lane;
'departed' means it exceeded half a lane; 'max_off_road_m' is the farthest a body corner got
beyond a road edge; in S3 'collided' means the two body rectangles overlapped and
'min_clearance_m' is the smallest gap between them. Metrics use every plant step."""


@app.command(help=SIMULATE_HELP)
def simulate(
    ctx: typer.Context,
    scenario: Annotated[ScenarioKind, typer.Option(help=SCENARIO_HELP)] = "s2",
    controller: Annotated[str, typer.Option(
        metavar="REF", help="esc (lane keeping and cruise control with ESC), mpc (the "
        "drift-capable nonlinear MPC), an installed plugin's name or an import path "
        "package.module:factory; 'drifteval controllers' lists them.")] = "esc",
    option: Annotated[Optional[list[KeyValue]], typer.Option(
        "--option", metavar="KEY=VALUE", parser=key_value, help="A controller option "
        "(repeatable), e.g. --option beta_max_deg=10 for the MPC; 'drifteval controllers' "
        "lists each controller's options.")] = None,
    vehicle: Annotated[Optional[list[KeyValue]], typer.Option(
        "--vehicle", metavar="FIELD=VALUE", parser=key_value, help="Change one field of the "
        "car (repeatable), e.g. --vehicle C_r=95000; any VehicleParams field, SI units.")] = None,
    belief: Annotated[Optional[list[str]], typer.Option(
        "--belief", metavar="FIELD=F", help=BELIEF_HELP)] = None,
    vehicle_preset: Annotated[Optional[str], typer.Option(
        "--vehicle-preset", metavar="NAME", help=f"Start from this parameter set, one of "
        f"{', '.join(vehicle_params.PRESETS)} (default {vehicle_params.DEFAULT_PRESET}).")] = None,
    base_mu: Annotated[Optional[float], typer.Option(
        "--base-mu", metavar="MU",
        help=f"Friction of the snow everywhere off the ice (default {friction.SNOW_MU:g}).")] = None,
    ice_mu: Annotated[Optional[float], typer.Option(
        "--ice-mu", metavar="MU",
        help=f"Friction of every ice patch (default {friction.ICE_MU:g}).")] = None,
    speed: Annotated[Optional[float], typer.Option(
        metavar="M/S", help="Reference speed V_ref in m/s; default: the scenario's ("
        + ", ".join(f"{k.upper()} {v:g}" for k, v in V_REF.items()) + ").")] = None,
    ice: IceOpt = None,
    no_ice: Annotated[bool, typer.Option(
        "--no-ice", help="No ice patches at all (snow everywhere).")] = False,
    trace: Annotated[Optional[Path], typer.Option(
        metavar="FILE", parser=ending_in(".parquet"), help="Write the down-sampled trace to this .parquet "
        "file, the scenario in its metadata; plot it with 'drifteval plot trace'.")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object (metrics plus "
                                          "scenario, controller, v_ref_mps).")] = False,
    trace_every: Annotated[int, typer.Option(
        metavar="N", min=1, help=f"Keep every n-th {CONTROL_MS:g} ms control step in the "
        "trace.")] = 5,
    other_speed: Annotated[Optional[float], _other("--other-speed")] = None,
    other_encounter_s: Annotated[Optional[float], _other("--other-encounter-s")] = None,
    other_ice_s: Annotated[Optional[float], _other("--other-ice-s")] = None,
    other_ice_length: Annotated[Optional[float], _other("--other-ice-length")] = None,
    other_delay: Annotated[Optional[float], _other("--other-delay")] = None,
    other_brake: Annotated[Optional[float], _other("--other-brake")] = None,
    other_steer_gain: Annotated[Optional[float], _other("--other-steer-gain")] = None,
    latency: LatencyOpt = None,
    jitter: JitterOpt = None,
    noise: NoiseOpt = None,
    bias: BiasOpt = None,
    loop_seed: Annotated[int, typer.Option(
        "--loop-seed", metavar="N", min=0, max=2**32 - 1,
        help="Seed of the sensor noise and jitter.")] = 0,
    road_preset: RoadPresetOpt = None,
    road_file: RoadFileOpt = None,
) -> None:
    from drifteval.control.options import OptionError
    from drifteval.control.registry import ControllerError
    from drifteval.sim.closed_loop import run

    if no_ice and ice:
        fail("--no-ice", "cannot be combined with --ice")
    other = {field: ctx.params[opt[2:].replace("-", "_")]
             for opt, (field, _, _) in OTHER_OPTIONS.items()}
    scenario_obj = scenario_or_fail(
        scenario, v_ref_mps=speed, ice=() if no_ice else ice, base_mu=base_mu, ice_mu=ice_mu,
        other={k: v for k, v in other.items() if v is not None}, vehicle_preset=vehicle_preset,
        vehicle={k: number_or_text(v) for k, v in as_dict("--vehicle", vehicle).items()},
        loop=_loop_options(latency, jitter, noise, bias, loop_seed),
        road=road_or_fail(road_preset, road_file))
    scenario_obj = believed_scenario(scenario_obj, belief)
    options = controller_options(controller, as_dict("--option", option))
    with bad_input("--option", OptionError), bad_input("--controller", ControllerError):
        outcome = run(scenario_obj, controller, trace_every=trace_every, **options)
    print_run(outcome, scenario_obj, controller, trace, as_json)
    if outcome.status != "ok":
        raise typer.Exit(code=3)


def _loop_options(latency, jitter, noise, bias, seed) -> dict[str, Any]:
    """The loop's fields from the options (empty: the ideal loop)."""
    loop: dict[str, Any] = {}
    if latency is not None:
        loop["latency_s"] = latency
    if jitter is not None:
        loop["jitter"] = jitter
    for option, name, pairs in (("--noise", "noise", noise), ("--bias", "bias", bias)):
        values = {}
        for channel, text in as_dict(option, pairs).items():
            value = number_or_text(text)
            if channel not in loop_config.CHANNELS:
                fail(option, f"unknown channel {channel!r}; allowed: {CHANNEL_LIST}")
            if not isinstance(value, (int, float)):
                fail(option, f"{channel} must be a number, got {text!r}")
            values[channel] = value
        if values:
            loop[name] = values
    if loop:
        loop["seed"] = seed
    return loop


@app.command()
def road(
    plot: Annotated[Optional[Path], typer.Option(
        metavar="FILE", parser=figure_path, help="Draw the road (XY and curvature over s) to this .png or "
                                 ".svg.")] = None,
    scenario: Annotated[ScenarioKind, typer.Option(
        help="The scenario whose ice patches to show.")] = "s2",
    ice: IceOpt = None,
    road_preset: RoadPresetOpt = None,
    road_file: RoadFileOpt = None,
) -> None:
    """Describe a road (default: the paper's two-lane road, clothoids between arcs) and
    optionally draw it."""
    sc = scenario_or_fail(scenario, ice=ice, road=road_or_fail(road_preset, road_file))
    r = sc.road
    typer.echo(f"road {r.name} ({r.hash()}): {r.length_m:g} m, {r.n_lanes_each_way} lane each way of "
               f"{r.lane_width_m:g} m, edges at e = {r.right_edge_m:g} / {r.left_edge_m:g} m, "
               f"R_min = {r.min_radius_m:.0f} m")
    for arc in r.arcs():
        typer.echo(f"  {arc.side}-hand arc R = {arc.radius_m:.0f} m, s = {arc.start_m:g}-"
                   f"{arc.end_m:g} m")
    for p in sc.patches:
        side = "" if p.full_width else f", {p.side} track" if p.e_m is None else \
            f", e = {p.e_m[0]:g}..{p.e_m[1]:g} m"
        typer.echo(f"  ice ({p.axle} axle{'s' if p.axle == 'both' else ''}{side}), mu = "
                   f"{p.mu:g}: s = {p.start_m:g}-{p.end_m:g} m")
    if plot is not None:
        from drifteval.plots.road import plot_road, save_figure

        figure = plot_road(r, sc.friction)
        with writing("--plot", plot):
            save_figure(figure, plot)
        typer.echo(f"figure: {plot}")


SMOKE_SPEC = Path(__file__).resolve().parents[2] / "campaigns" / "smoke.toml"


@app.command()
def demo(
    spec: Annotated[Optional[Path], typer.Option(
        metavar="TOML", help="Campaign spec; default: the repository's "
                             "campaigns/smoke.toml.")] = None,
    results: Annotated[Path, typer.Option(
        metavar="DIR", help="Results folder; the campaign goes to DIR/<name>/.")] = Path("results"),
    jobs: Annotated[Optional[int], typer.Option(
        metavar="N", min=1, help="Worker processes; default: one per core.")] = None,
) -> None:
    """Run the smoke campaign and print its Table I.

    MPC and ESC on S2 with random ice patches at two speeds, a few minutes on 2 cores; resumed
    if its folder exists."""
    from drifteval.cli.campaign import launch_and_report, load_spec

    path = spec or (SMOKE_SPEC if SMOKE_SPEC.is_file() else Path("campaigns") / "smoke.toml")
    launch_and_report(load_spec(path), results, jobs=jobs)
