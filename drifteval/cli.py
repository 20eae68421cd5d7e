"""Command line: ``drifteval simulate | road | demo | plot trace | run | resume | status | table |
query``.

One :class:`typer.Typer` app with a sub-app per command group (``plot``; later ``bench`` and
``analyze``). Heavy imports (JAX models, pandas, matplotlib) happen inside the commands, so
``--help`` stays quick. Bad input is one line on stderr, ``Error: --OPTION ...``, exit code 2,
never a traceback (:func:`fail`).
"""

from __future__ import annotations

import json
import math
import os
import sys
from pathlib import Path
from typing import Annotated, Any, NoReturn, Optional

import typer

app = typer.Typer(
    help="Monte Carlo evaluation of drift-capable MPC versus ESC in winter driving scenarios "
    "(Weiss et al., TRI): simulate one closed-loop run, draw the road, plot a trace.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_show_locals=False,
)
plot_app = typer.Typer(help="Figures from stored results.", no_args_is_help=True)
app.add_typer(plot_app, name="plot")

SCENARIOS = ("s1", "s2", "s3")
ICE_METAVAR = "AXLE:START:LEN"
ICE_HELP = (
    "Ice patch AXLE:START_M:LENGTH_M[:MU], AXLE one of front, rear, both; MU defaults to 0.1. "
    "Repeat for several patches. Any --ice replaces the scenario's patches (S2: front:147:10, "
    "rear:415:10, both:600:10)."
)


def fail(option: str, message: str) -> NoReturn:
    """Bad input: ``Error: <option> <message>`` on stderr, exit code 2."""
    typer.echo(f"Error: {option} {message}", err=True)
    raise typer.Exit(code=2)


# -- shared option parsing ------------------------------------------------------------------------


def _scenario_from_options(scenario: str, speed: str | float | None, ice: list[str] | None,
                           no_ice: bool = False):
    from drifteval.scenario.friction import MAX_PATCHES, from_spec_strings, validate_on_road
    from drifteval.scenario.scenarios import MAX_V_REF_MPS, make_scenario
    from drifteval.scenario.road import paper_road

    kind = scenario.lower()
    if kind not in SCENARIOS:
        fail("--scenario", f"must be one of {', '.join(SCENARIOS)} (got {scenario!r})")
    if speed is not None:
        try:
            speed = float(speed)
        except ValueError:
            fail("--speed", f"must be a number in m/s (got {speed!r})")
        if not math.isfinite(speed) or speed <= 0.0:
            fail("--speed", f"must be > 0 m/s (got {speed:g})")
        if speed > MAX_V_REF_MPS:
            fail("--speed", f"must be at most {MAX_V_REF_MPS:g} m/s (got {speed:g})")
    patches = () if no_ice else None
    if ice and no_ice:
        fail("--no-ice", "cannot be combined with --ice")
    if ice:
        try:
            patches = from_spec_strings(ice)
        except ValueError as err:
            fail("--ice", str(err))
        if len(patches) > MAX_PATCHES:
            fail("--ice", f"takes at most {MAX_PATCHES} patches (got {len(patches)})")
        try:
            validate_on_road(patches, paper_road())
        except ValueError as err:
            fail("--ice", str(err))
    try:
        return make_scenario(kind, speed, patches=patches)
    except ValueError as err:  # anything the scenario itself rejects
        fail("--scenario", str(err))


def _check_figure_path(option: str, path: Path) -> None:
    if path.suffix.lower() not in (".png", ".svg"):
        fail(option, f"must end in .png or .svg (got {str(path)!r})")


def _metrics_row(outcome, scenario, controller: str) -> dict[str, Any]:
    row: dict[str, Any] = {"scenario": scenario.kind, "controller": controller,
                           "v_ref_mps": scenario.v_ref_mps}  # fmt: skip
    for key, value in outcome.metrics.items():
        if isinstance(value, float) and not math.isfinite(value):
            value = None  # JSON has no NaN
        row[key] = value
    return row


def _print_table(row: dict[str, Any], title: str, message: str) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(show_header=True, header_style="bold")
    table.add_column("metric")
    table.add_column("value", justify="right")
    for key, value in row.items():
        if isinstance(value, bool):
            text = "yes" if value else "no"
        elif isinstance(value, float):
            text = f"{value:.3f}" if abs(value) < 1e4 else f"{value:.4g}"
        elif value is None:
            text = "-"
        else:
            text = str(value)
        table.add_row(key, text)
    console = Console()
    console.print(title, style="bold", highlight=False)
    console.print(table)
    console.print(message, highlight=False)


def _simulate(scenario_obj, controller: str, options: dict[str, Any], trace_path: Path | None,
              as_json: bool, trace_every: int) -> str:  # fmt: skip
    """Run, print, write the trace; the run's status."""
    from drifteval.sim.closed_loop import run, write_trace

    outcome = run(scenario_obj, controller, trace_every=trace_every, **options)
    row = _metrics_row(outcome, scenario_obj, controller)
    if trace_path is not None:
        write_trace(trace_path, outcome.trace, scenario_obj, metrics=row, controller=controller)
    if as_json:
        typer.echo(json.dumps(row, allow_nan=False))
    else:
        patches = ", ".join(f"{p.axle}:{p.start_m:g}:{p.length_m:g}" for p in scenario_obj.patches)
        title = (f"{controller} on {scenario_obj.kind.upper()} at "
                 f"{scenario_obj.v_ref_mps:g} m/s, ice: {patches or 'none'}")
        if scenario_obj.other is not None:
            o = scenario_obj.other
            title += (f"; oncoming car at {o.v0_mps:g} m/s, ice {o.ice_s_m - o.ice_length_m:g}-"
                      f"{o.ice_s_m:g} m, delay {o.reaction_delay_s:g} s, brake {o.brake_level:g}, "
                      f"steer gain {o.steer_gain_radpm:g} rad/m")
        message = f"{outcome.status}: {outcome.message}"
        if trace_path is not None:
            message += f"\ntrace: {trace_path}"
        _print_table(row, title, message)
    return outcome.status


def _key_values(option: str, items: list[str] | None) -> dict[str, str]:
    """``KEY=VALUE`` strings (repeatable options) as a dict, refusing repeats."""
    out: dict[str, str] = {}
    for item in items or ():
        key, sep, value = item.partition("=")
        key, value = key.strip(), value.strip()
        if not sep or not key or not value:
            fail(option, f"must be KEY=VALUE (got {item!r})")
        if key in out:
            fail(option, f"gives {key} twice")
        out[key] = value
    return out


def _controller_options(controller: str, items: list[str] | None) -> dict[str, Any]:
    """``--option KEY=VALUE`` parsed by the controller's own option declaration."""
    from drifteval.control.options import OptionError
    from drifteval.control.registry import ControllerError, resolve

    raw = _key_values("--option", items)
    try:
        info = resolve(controller)
        declared = {o.name: o for o in info.options}
        open_ended = info.open_ended
    except ControllerError as err:
        fail("--controller", str(err))
    out: dict[str, Any] = {}
    for key, text in raw.items():
        if key not in declared:
            if open_ended:
                out[key] = _number_or_text(text)
                continue
            fail("--option", f"{key}: unknown option of {controller!r}; allowed: "
                 f"{', '.join(declared) or 'none'} (see 'drifteval controllers')")  # fmt: skip
        try:
            out[key] = declared[key].parse(text)
        except OptionError as err:
            fail("--option", str(err))
    return out


def _number_or_text(text: str) -> Any:
    try:
        return float(text)
    except ValueError:
        return text


def _with_car_and_friction(scenario_obj, preset: str | None, fields: list[str] | None,
                           base_mu: float | None, ice_mu: float | None):  # fmt: skip
    """The scenario with ``--vehicle-preset``, ``--vehicle F=V``, ``--base-mu``, ``--ice-mu``."""
    import dataclasses

    from drifteval.scenario.friction import MAX_MU, FrictionMap
    from drifteval.vehicle import params as vp

    car = scenario_obj.vehicle
    if preset is not None:
        try:
            car = vp.preset(preset)
        except vp.VehicleParamError as err:
            fail("--vehicle-preset", str(err).removeprefix("vehicle preset "))
    changes = {}
    for name, text in _key_values("--vehicle", fields).items():
        try:
            changes[name] = vp.check_field(name, _number_or_text(text))
        except vp.VehicleParamError as err:
            fail("--vehicle", str(err).removeprefix("vehicle "))
    try:
        car = car.replace(**changes).validate()
    except vp.VehicleParamError as err:
        fail("--vehicle", str(err).removeprefix("vehicle "))
    for option, value in (("--base-mu", base_mu), ("--ice-mu", ice_mu)):
        if value is not None and not (math.isfinite(value) and 0.0 < value <= MAX_MU):
            fail(option, f"must be in (0, {MAX_MU:g}] (got {value:g})")
    fric = scenario_obj.friction
    patches = fric.patches if ice_mu is None else tuple(
        dataclasses.replace(p, mu=ice_mu) for p in fric.patches)  # fmt: skip
    friction = FrictionMap(base_mu=fric.base_mu if base_mu is None else base_mu, patches=patches)
    return scenario_obj.replace(vehicle=car, friction=friction)


# -- commands -------------------------------------------------------------------------------------


# The oncoming car's options of 'simulate' (S3 only): option name -> OtherVehicle field, unit.
OTHER_OPTIONS = {
    "--other-speed": ("v0_mps", "m/s"),
    "--other-encounter-s": ("encounter_s_m", "m"),
    "--other-ice-s": ("ice_s_m", "m"),
    "--other-ice-length": ("ice_length_m", "m"),
    "--other-delay": ("reaction_delay_s", "s"),
    "--other-brake": ("brake_level", ""),
    "--other-steer-gain": ("steer_gain_radpm", "rad/m"),
}


def _with_other_options(scenario_obj, values: dict[str, Optional[float]]):
    """S3 with the given oncoming-car options (None = the scenario's default) applied."""
    given = {name: v for name, v in values.items() if v is not None}
    if not given:
        return scenario_obj
    if scenario_obj.other is None:
        fail(next(iter(given)), f"needs --scenario s3 (got {scenario_obj.kind})")
    for name, value in given.items():
        if not math.isfinite(value):
            fail(name, f"must be a finite number (got {value})")
    changes = {OTHER_OPTIONS[name][0]: value for name, value in given.items()}
    try:
        return scenario_obj.replace(other=scenario_obj.other.replace(**changes))
    except ValueError as err:
        fail(next(iter(given)) if len(given) == 1 else "--other-*", str(err))


@app.command()
def simulate(
    scenario: Annotated[str, typer.Option(
        metavar="s1|s2|s3",
        help="Scenario: s1 (too fast for the curves, V_ref 32 m/s, snow), s2 (ice patches, "
             "V_ref 25 m/s) or s3 (an oncoming car slides on ice into the ego lane, V_ref "
             "25 m/s, 380 m from s = 200 m).")] = "s2",
    controller: Annotated[str, typer.Option(
        metavar="REF", help="Controller: esc (lane keeping + cruise control with ESC), mpc (the "
                            "drift-capable nonlinear MPC), an installed plugin's name or an "
                            "import path package.module:factory ('drifteval controllers' lists "
                            "them).")] = "esc",
    option: Annotated[Optional[list[str]], typer.Option(
        "--option", metavar="KEY=VALUE",
        help="A controller option (repeatable), e.g. --option beta_max_deg=10 for the MPC; "
             "'drifteval controllers' lists each controller's options.")] = None,
    vehicle: Annotated[Optional[list[str]], typer.Option(
        "--vehicle", metavar="FIELD=VALUE",
        help="Change one field of the car (repeatable), e.g. --vehicle C_r=95000; any "
             "VehicleParams field, SI units.")] = None,
    vehicle_preset: Annotated[Optional[str], typer.Option(
        "--vehicle-preset", metavar="NAME", help="Start from this parameter set (default "
                                                 "lc500).")] = None,
    base_mu: Annotated[Optional[float], typer.Option(
        "--base-mu", metavar="MU", help="Friction of the snow everywhere off the ice (default "
                                        "0.4).")] = None,
    ice_mu: Annotated[Optional[float], typer.Option(
        "--ice-mu", metavar="MU", help="Friction of every ice patch (default 0.1).")] = None,
    speed: Annotated[Optional[str], typer.Option(
        metavar="M/S",
        help="Reference speed V_ref in m/s; default: the scenario's (S1 32, S2 25).")] = None,
    ice: Annotated[Optional[list[str]], typer.Option(metavar=ICE_METAVAR, help=ICE_HELP)] = None,
    no_ice: Annotated[bool, typer.Option(
        "--no-ice", help="No ice patches at all (snow everywhere, mu 0.4).")] = False,
    trace: Annotated[Optional[Path], typer.Option(
        help="Write the down-sampled trace (10 Hz) to this Parquet file, scenario in its "
             "metadata; plot it with 'drifteval plot trace'.")] = None,
    as_json: Annotated[bool, typer.Option(
        "--json", help="Print one JSON object (metrics plus scenario, controller, v_ref_mps) "
                       "instead of a table.")] = False,
    trace_every: Annotated[int, typer.Option(
        help="Keep every n-th 20 ms control step in the trace.")] = 5,
    other_speed: Annotated[Optional[float], typer.Option(
        "--other-speed", metavar="M/S", help="S3: the oncoming car's speed (default 25).")] = None,
    other_encounter_s: Annotated[Optional[float], typer.Option(
        "--other-encounter-s", metavar="M",
        help="S3: where both cars would meet at their initial speeds; sets the oncoming car's "
             "start (default 385).")] = None,
    other_ice_s: Annotated[Optional[float], typer.Option(
        "--other-ice-s", metavar="M",
        help="S3: s where the oncoming car reaches its ice patch (both axles, mu 0.1, in its "
             "lane only; default 500).")] = None,
    other_ice_length: Annotated[Optional[float], typer.Option(
        "--other-ice-length", metavar="M", help="S3: length of that patch (default 30).")] = None,
    other_delay: Annotated[Optional[float], typer.Option(
        "--other-delay", metavar="S",
        help="S3: the other driver's reaction time from both axles on ice to the panic "
             "(default 0.25).")] = None,
    other_brake: Annotated[Optional[float], typer.Option(
        "--other-brake", metavar="FRAC",
        help="S3: panic brake torque as a fraction of the brake limits, 0-1, no ABS "
             "(default 0.15).")] = None,
    other_steer_gain: Annotated[Optional[float], typer.Option(
        "--other-steer-gain", metavar="RAD/M",
        help="S3: panic steering back toward its lane, rad per m of lateral offset "
             "(default 0.3).")] = None,
) -> None:
    """Simulate one closed-loop run and print its metrics. Exit code 0 when the run's status is
    ok, 3 when it is not (diverged, error, solver_failed), 2 for bad input.

    S1/S2 run 800 m, S3 380 m; a run stops at |e| > 20 m or, in S3, at a collision.

    Lateral errors are |e - e_ref| of the centre of mass from the centre of the right lane; 'departed' means it exceeded half a lane (1.85 m); 'max_off_road_m' is the farthest a body corner got beyond a road edge; in S3 'collided' means the two body rectangles overlapped and 'min_clearance_m' is the smallest gap between them. Metrics use every 1 ms plant step.
    """
    scenario_obj = _scenario_from_options(scenario, speed, ice, no_ice)
    scenario_obj = _with_other_options(scenario_obj, {
        "--other-speed": other_speed, "--other-encounter-s": other_encounter_s,
        "--other-ice-s": other_ice_s, "--other-ice-length": other_ice_length,
        "--other-delay": other_delay, "--other-brake": other_brake,
        "--other-steer-gain": other_steer_gain,
    })  # fmt: skip
    if trace_every < 1:
        fail("--trace-every", f"must be >= 1 (got {trace_every})")
    if trace is not None and trace.suffix.lower() != ".parquet":
        fail("--trace", f"must end in .parquet (got {str(trace)!r})")
    scenario_obj = _with_car_and_friction(scenario_obj, vehicle_preset, vehicle, base_mu, ice_mu)
    options = _controller_options(controller, option)
    _check_controller_builds(controller, scenario_obj, options)
    status = _simulate(scenario_obj, controller, options, trace, as_json, trace_every)
    if status != "ok":
        raise typer.Exit(code=3)


def _check_controller_builds(controller: str, scenario_obj, options: dict[str, Any]) -> None:
    from drifteval.control.options import OptionError
    from drifteval.control.registry import ControllerError, make_controller

    try:
        make_controller(controller, scenario_obj, **options)
    except OptionError as err:
        fail("--option", str(err))
    except (ControllerError, ValueError, TypeError) as err:
        fail("--controller", str(err))


@app.command("controllers")
def controllers_cmd(
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON instead of tables.")] = False,
) -> None:
    """List the controllers available here (built-in and installed plugins) with their options,
    types, ranges and defaults. Any 'package.module:factory' import path works too."""
    from drifteval.control.registry import ControllerError, available

    listing = []
    for info in available():
        try:
            opts = [{"name": o.name, "type": o.kind, "default": o.default, "allowed": o.allowed(),
                     "doc": o.doc} for o in info.options]  # fmt: skip
            entry = {"name": info.ref, "source": info.source, "factory": info.target,
                     "doc": info.doc, "options": opts}  # fmt: skip
        except ControllerError as err:
            entry = {"name": info.ref, "source": info.source, "factory": info.target,
                     "error": str(err), "options": []}  # fmt: skip
        listing.append(entry)
    if as_json:
        typer.echo(json.dumps(listing, default=str))
        return
    from rich.console import Console
    from rich.table import Table

    console = Console(width=max(Console().width, 130))
    for entry in listing:
        console.print(f"{entry['name']}  ({entry['source']}: {entry['factory']})", style="bold",
                      highlight=False)  # fmt: skip
        if "error" in entry:
            console.print(f"  cannot load: {entry['error']}", highlight=False)
            continue
        if entry["doc"]:
            console.print(f"  {entry['doc']}", highlight=False)
        table = Table(show_header=True, header_style="bold", box=None, pad_edge=False)
        for col in ("option", "type", "default", "allowed", "about"):
            table.add_column(col, overflow="fold")
        for o in entry["options"]:
            about = o["doc"].split("; ")[0]
            about = about if len(about) <= 60 else about[:57] + "..."
            table.add_row(o["name"], o["type"], str(o["default"]), o["allowed"], about)
        console.print(table)
        console.print()


@app.command()
def road(
    plot: Annotated[Optional[Path], typer.Option(
        help="Write the road figure (XY and curvature over s) to this .png or .svg.")] = None,
    scenario: Annotated[str, typer.Option(
        metavar="s1|s2", help="Scenario whose ice patches to draw: s1 (none) or s2.")] = "s2",
    ice: Annotated[Optional[list[str]], typer.Option(metavar=ICE_METAVAR, help=ICE_HELP)] = None,
) -> None:
    """Describe the paper's two-lane road (R_min 198 m, clothoids) and optionally draw it."""
    if plot is not None:
        _check_figure_path("--plot", plot)
    scenario_obj = _scenario_from_options(scenario, None, ice)
    road_obj = scenario_obj.road
    curves = []
    knots = list(zip(road_obj.knots_s, road_obj.knots_kappa))
    for (s0, k0), (s1, k1) in zip(knots[:-1], knots[1:]):
        if k0 == k1 and k0 != 0.0:
            side = "left" if k0 > 0 else "right"
            curves.append(f"  {side}-hand arc R = {1.0 / abs(k0):.0f} m, s = {s0:g}-{s1:g} m")
    typer.echo(f"road: {road_obj.length_m:g} m, {road_obj.n_lanes_each_way} lane each way of "
               f"{road_obj.lane_width_m:g} m, edges at e = {road_obj.right_edge_m:g} / "
               f"{road_obj.left_edge_m:g} m, R_min = {road_obj.min_radius_m:.0f} m")
    typer.echo("\n".join(curves))
    for p in scenario_obj.patches:
        typer.echo(f"  ice ({p.axle} axle{'s' if p.axle == 'both' else ''}), mu = {p.mu:g}: "
                   f"s = {p.start_m:g}-{p.end_m:g} m")
    if plot is not None:
        from drifteval.plots.road import plot_road, save_figure

        save_figure(plot_road(road_obj, scenario_obj.friction), plot)
        typer.echo(f"figure: {plot}")


@app.command()
def demo(
    spec: Annotated[Optional[Path], typer.Option(
        metavar="TOML", help="Campaign spec; default: the repository's campaigns/smoke.toml.")] = None,
    results: Annotated[Path, typer.Option(
        metavar="DIR", help="Results folder; the campaign goes to DIR/<name>/.")] = Path("results"),
    jobs: Annotated[Optional[int], typer.Option(
        metavar="N", help="Worker processes; default: one per core.")] = None,
) -> None:
    """Run the smoke campaign (MPC and ESC on S2 with random ice patches at two speeds; a few
    minutes on 2 cores), resuming it if results/smoke exists, and print its Table I."""
    path = spec if spec is not None else _smoke_spec()
    _launch(_load_spec(path), results, jobs, extend=False, retry_failed=False, max_runs=None)


@plot_app.command("trace")
def plot_trace_cmd(
    trace: Annotated[Path, typer.Argument(help="A trace written by 'simulate --trace'.")],
    output: Annotated[Path, typer.Option(
        "--output", "-o", help="Figure file, .png or .svg.")] = Path("trace.png"),
) -> None:
    """Plot V, e - e_ref, beta, r, delta and the torques against s, ice patches shaded."""
    _check_figure_path("--output", output)
    if not trace.is_file():
        fail("TRACE", f"is not a file (got {str(trace)!r})")
    from drifteval.plots.road import save_figure
    from drifteval.plots.trace import plot_trace
    from drifteval.sim.closed_loop import read_trace

    try:
        frame, scenario_obj = read_trace(trace)
    except Exception as err:  # noqa: BLE001 - any unreadable file is bad input here
        fail("TRACE", f"is not a drifteval trace ({err})")
    controller = frame.attrs.get("controller") or "run"
    title = (f"{str(controller).upper()}, {scenario_obj.kind.upper()}, "
             f"{scenario_obj.v_ref_mps:g} m/s")
    save_figure(plot_trace(frame, scenario_obj, title=title), output)
    typer.echo(f"figure: {output}")


@plot_app.command("snapshots")
def plot_snapshots_cmd(
    trace: Annotated[Path, typer.Argument(help="An S3 trace written by 'simulate --trace'.")],
    output: Annotated[Path, typer.Option(
        "--output", "-o", help="Figure file, .png or .svg.")] = Path("snapshots.png"),
    panels: Annotated[int, typer.Option(min=1, max=8, help="Number of stacked panels.")] = 3,
    times: Annotated[Optional[str], typer.Option(
        metavar="T1,T2,...",
        help="Snapshot instants in s, split evenly over the panels; default: 12 instants from "
             "1.6 s before to 2.4 s after the closest approach.")] = None,
) -> None:
    """Draw both cars on the road at several instants (the paper's S3 figure): body
    rectangles along the body heading, arrows along the velocity, so sideslip shows."""
    _check_figure_path("--output", output)
    if not trace.is_file():
        fail("TRACE", f"is not a file (got {str(trace)!r})")
    instants = None
    if times is not None:
        try:
            instants = [float(v) for v in times.split(",") if v.strip()]
        except ValueError:
            fail("--times", f"must be comma-separated numbers in s (got {times!r})")
        if not instants or not all(math.isfinite(v) for v in instants):
            fail("--times", f"must be comma-separated numbers in s (got {times!r})")
    from drifteval.plots.road import save_figure
    from drifteval.plots.snapshots import plot_snapshots
    from drifteval.sim.closed_loop import read_trace

    try:
        frame, scenario_obj = read_trace(trace)
    except Exception as err:  # noqa: BLE001 - any unreadable file is bad input here
        fail("TRACE", f"is not a drifteval trace ({err})")
    controller = frame.attrs.get("controller") or "run"
    metrics = frame.attrs.get("metrics") or {}
    title = f"{str(controller).upper()}, {scenario_obj.kind.upper()}"
    if "collided" in metrics:
        title += (f": collided {'yes' if metrics['collided'] else 'no'}, min clearance "
                  f"{metrics.get('min_clearance_m') or 0.0:.2f} m, off road "
                  f"{metrics.get('max_off_road_m') or 0.0:.2f} m, max |beta| "
                  f"{metrics.get('max_abs_beta_deg') or 0.0:.0f} deg")
    try:
        figure = plot_snapshots(frame, scenario_obj, times=instants, n_panels=panels,
                                title=title)  # fmt: skip
    except ValueError as err:
        fail("TRACE", str(err))
    save_figure(figure, output)
    typer.echo(f"figure: {output}")


bench_app = typer.Typer(
    help="Benchmarks: plant throughput and MPC real-time performance on this machine "
    "(measured, never asserted; quote medians from one run).",
    no_args_is_help=True,
)
app.add_typer(bench_app, name="bench")


@bench_app.command("plant")
def bench_plant_cmd(
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON instead of text.")] = False,
    seconds: Annotated[float, typer.Option(help="Simulated seconds per repeat.", min=0.1)] = 20.0,
) -> None:
    """Plant throughput (simulated s per wall s, one core) and JIT compile time, cold and cached."""
    from drifteval.bench.plant import format_plant_bench, run_plant_bench

    d = run_plant_bench(seconds=seconds)
    typer.echo(json.dumps(d, indent=2) if as_json else format_plant_bench(d))


@bench_app.command("mpc")
def bench_mpc_cmd(
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON instead of text.")] = False,
    speed: Annotated[float, typer.Option(help="V_ref of the S2 run, m/s.", min=1.0, max=40.0)] = 25.0,
    tight: Annotated[bool, typer.Option(
        help="Also run the tight-tolerance reference (eps 1e-6, 8 SQP iterations).")] = True,
    compile_times: Annotated[bool, typer.Option(
        help="Also measure fresh-process start-up with an empty and a filled JAX cache.")] = True,
) -> None:
    """MPC closed loop on S2: solve time per replan (median/p90/p99/max), SQP and OSQP iterations, where the time goes, solution quality vs a tight solve, compile time."""  # noqa: E501
    from drifteval.bench.mpc import format_mpc_bench, run_mpc_bench

    d = run_mpc_bench(speed_mps=speed, tight=tight, compile_times=compile_times)
    typer.echo(json.dumps(d, indent=2) if as_json else format_mpc_bench(d))


@bench_app.command("store")
def bench_store_cmd(
    n_runs: Annotated[int, typer.Argument(metavar="N", help="Fake runs to write.", min=1)] = 100_000,
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON instead of text.")] = False,
    dry_run_runs: Annotated[int, typer.Option(
        "--dry-run-runs", metavar="M", min=0,
        help="Also time 'run --dry-run' of a spec of M runs (0: skip).")] = 1_000_000,
    folder: Annotated[Optional[Path], typer.Option(
        "--dir", metavar="DIR", help="Work folder (kept); default: a temporary one.")] = None,
) -> None:
    """The campaign store at scale: N fake rows written through the real store code, then table, status, a resume check and a dry run timed."""  # noqa: E501
    from drifteval.bench.store import format_store_bench, run_store_bench

    d = run_store_bench(n_runs, folder=folder, dry_run_runs=dry_run_runs)
    typer.echo(json.dumps(d, indent=2) if as_json else format_store_bench(d))


# -- campaigns --------------------------------------------------------------------------------------

TABLE_FORMAT_HELP = "Output format: text, md, csv or json."
FolderArg = Annotated[Path, typer.Argument(metavar="FOLDER", help="A campaign folder, "
                                           "e.g. results/paper-table1.")]  # fmt: skip
JobsOpt = Annotated[Optional[int], typer.Option(
    "--jobs", "-j", metavar="N", help="Worker processes (one per core, each pinned to its own "
                                      "core); default: the number of cores.")]  # fmt: skip
RetryOpt = Annotated[bool, typer.Option(
    "--retry-failed", help="Also rerun finished runs whose status is not ok.")]
MaxRunsOpt = Annotated[Optional[int], typer.Option(
    "--max-runs", metavar="N", help="Run at most N of the remaining runs, then stop.")]
BackendOpt = Annotated[str, typer.Option(
    "--backend", metavar="loky|dask",
    help="loky: worker processes on this machine; dask: a Dask cluster (extra 'dask', see "
         "--scheduler), this process still the only writer of the results.")]
SchedulerOpt = Annotated[Optional[str], typer.Option(
    "--scheduler", metavar="tcp://HOST:PORT",
    help="With --backend dask: the Dask scheduler's address; default: a local cluster of --jobs "
         "worker processes on 127.0.0.1.")]
JaxCacheOpt = Annotated[Optional[Path], typer.Option(
    "--jax-cache", metavar="DIR",
    help="With --backend dask: the workers' JAX compilation cache, e.g. on shared storage; "
         "default: each worker's DRIFTEVAL_JAX_CACHE or ~/.cache/drifteval/jax.")]
RunTimeoutOpt = Annotated[Optional[float], typer.Option(
    "--run-timeout", metavar="SECONDS",
    help="Wall-clock limit of one run: a run past it has its worker killed and ends as "
         "'timeout'; default: [campaign] run_timeout_s, else 20x the run's simulated-time limit "
         "plus 120 s (local workers; not enforced on a Dask cluster).")]
AllowCodeChangeOpt = Annotated[bool, typer.Option(
    "--allow-code-change",
    help="Resume or extend a folder run with other drifteval sources or package versions; the "
         "manifest keeps both and the tables say 'mixed provenance'.")]


def _error(message: str, code: int = 2) -> NoReturn:
    typer.echo(f"Error: {message}", err=True)
    raise typer.Exit(code=code)


def _smoke_spec() -> Path:
    here = Path(__file__).resolve().parent.parent / "campaigns" / "smoke.toml"
    return here if here.is_file() else Path("campaigns") / "smoke.toml"


def _load_spec(path: Path):
    from drifteval.campaign.spec import SpecError, load_campaign

    try:
        return load_campaign(path)
    except SpecError as err:
        _error(str(err))


def _load_folder(folder: Path):
    from drifteval.campaign.launch import CampaignError, load_folder_campaign
    from drifteval.campaign.spec import SpecError
    from drifteval.campaign.store import StoreError

    if not folder.is_dir():
        _error(f"FOLDER is not a directory (got {str(folder)!r})")
    try:
        return load_folder_campaign(folder)
    except (CampaignError, SpecError, StoreError) as err:
        _error(" ".join(str(err).split()))
    except (OSError, ValueError, KeyError) as err:
        _error(f"FOLDER {folder} has an unreadable manifest.json ({err})")


def _check_jobs(jobs: Optional[int]) -> int:
    from drifteval.campaign.pool import default_jobs

    if jobs is None:
        return default_jobs()
    if jobs < 1:
        _error(f"--jobs must be >= 1 (got {jobs})")
    return jobs


def _check_format(fmt: str, allowed: tuple[str, ...]) -> str:
    if fmt not in allowed:
        _error(f"--format must be one of {', '.join(allowed)} (got {fmt!r})")
    return fmt


def _launch(campaign, results: Path, jobs: Optional[int], *, extend: bool, retry_failed: bool,
            max_runs: Optional[int], backend: str = "loky", scheduler: Optional[str] = None,
            jax_cache: Optional[Path] = None, run_timeout: Optional[float] = None,
            allow_code_change: bool = False) -> None:  # fmt: skip
    from drifteval.campaign.aggregate import format_frame, table_title
    from drifteval.campaign.launch import BACKENDS, CampaignError, launch
    from drifteval.campaign.store import LockError, StoreError

    n_jobs = _check_jobs(jobs)
    if max_runs is not None and max_runs < 0:
        _error(f"--max-runs must be >= 0 (got {max_runs})")
    if run_timeout is not None and not (math.isfinite(run_timeout) and run_timeout > 0):
        _error(f"--run-timeout must be a number of seconds > 0 (got {run_timeout:g})")
    if results.exists() and not results.is_dir():
        _error(f"--results must be a folder (got the file {str(results)!r})")
    if backend not in BACKENDS:
        _error(f"--backend must be one of {', '.join(BACKENDS)} (got {backend!r})")
    if backend != "dask" and (scheduler is not None or jax_cache is not None):
        _error(f"{'--scheduler' if scheduler is not None else '--jax-cache'} needs --backend dask")
    if scheduler is not None and not _is_scheduler_address(scheduler):
        _error(f"--scheduler must be an address like tcp://HOST:PORT (got {scheduler!r})")
    same_backend = "" if backend == "loky" else (
        f" --backend {backend}" + (f" --scheduler {scheduler}" if scheduler else ""))
    try:
        report = launch(campaign, results, jobs=n_jobs, extend=extend,
                        retry_failed=retry_failed, max_runs=max_runs, backend=backend,
                        scheduler=scheduler, jax_cache=jax_cache, run_timeout_s=run_timeout,
                        allow_code_change=allow_code_change)  # fmt: skip
    except (CampaignError, StoreError) as err:
        _error(" ".join(str(err).split()))
    except OSError as err:  # e.g. a full disk outside the store's own writes
        _error(f"{err.strerror or err}{f' ({err.filename})' if err.filename else ''}; the runs "
               f"stored so far are kept")  # fmt: skip
    except LockError as err:
        _error(str(err), code=1)
    except KeyboardInterrupt:
        from drifteval.campaign.launch import campaign_folder

        _error(f"interrupted; finished runs are kept, resume with: drifteval resume "
               f"{campaign_folder(campaign, results)}{same_backend}", code=130)  # fmt: skip
    folder = report.folder
    rate = report.n_ran / report.elapsed_s * 3600.0 if report.elapsed_s > 0 and report.n_ran else 0
    typer.echo(format_frame(report.table, "text", title=table_title(campaign, report.table)))
    typer.echo(f"tables: {folder / 'tables'}/summary.{{parquet,md,csv}}")
    typer.echo(f"this launch: {report.n_ran} run(s) finished ({report.n_failed} failed) in "
               f"{report.elapsed_s:.1f} s on {report.n_workers or n_jobs} worker(s)"
               + (f", {rate:.0f} runs/hour" if rate else ""))  # fmt: skip
    if report.interrupted:
        n_done = int(report.table.n_done.sum())
        typer.echo(f"interrupted: {n_done} runs done of {report.n_expected}, resume with: "
                   f"drifteval resume {folder}{same_backend}", err=True)  # fmt: skip
        raise typer.Exit(code=130)


@app.command("run")
def run_cmd(
    spec: Annotated[Path, typer.Argument(metavar="SPEC", help="Campaign spec (TOML), e.g. "
                                         "campaigns/paper-table1.toml.")],  # fmt: skip
    results: Annotated[Path, typer.Option(
        metavar="DIR", help="Results folder; the campaign goes to DIR/<name>/.")] = Path("results"),
    jobs: JobsOpt = None,
    dry_run: Annotated[bool, typer.Option(
        "--dry-run", help="List the runs (id, grid point, ice patches, done or not); run "
                          "nothing, write nothing.")] = False,
    extend: Annotated[bool, typer.Option(
        "--extend", help="Accept a spec that only adds runs (ice sets, speeds, controllers) to "
                         "the folder's.")] = False,
    retry_failed: RetryOpt = False,
    max_runs: MaxRunsOpt = None,
    backend: BackendOpt = "loky",
    scheduler: SchedulerOpt = None,
    jax_cache: JaxCacheOpt = None,
    run_timeout: RunTimeoutOpt = None,
    allow_code_change: AllowCodeChangeOpt = False,
) -> None:
    """Run a campaign: every (ice set, controller, speed) of the spec on a pool of workers, one
    Parquet row per run under DIR/<name>/runs/, then Table I. Running it again resumes it."""
    campaign = _load_spec(spec)
    if dry_run:
        _dry_run(campaign, results, retry_failed)
        return
    _launch(campaign, results, jobs, extend=extend, retry_failed=retry_failed, max_runs=max_runs,
            backend=backend, scheduler=scheduler, jax_cache=jax_cache, run_timeout=run_timeout,
            allow_code_change=allow_code_change)  # fmt: skip


def _is_scheduler_address(address: str) -> bool:
    import re

    return re.fullmatch(r"(tcp|tls|inproc|ucx|ws|wss)://\S+", address) is not None


def _dry_run(campaign, results: Path, retry_failed: bool) -> None:
    """One line per run, streamed (nothing is written): a spec of 10^6 runs prints 10^6 lines."""
    from drifteval.campaign.launch import CampaignError, campaign_folder, check_against_folder
    from drifteval.campaign.launch import run_source
    from drifteval.campaign.store import CampaignStore, StoreError

    folder = campaign_folder(campaign, results)
    store = CampaignStore(folder)
    try:
        note = check_against_folder(campaign, store, extend=True)
    except (CampaignError, StoreError) as err:
        note = f"warning: {' '.join(str(err).split())}"
    # one streamed pass over the runs: the folder's ids, not the expected table, say what is done
    done = store.done_ids()
    failed: set[str] = set()
    if retry_failed and done:
        rows = store.read_rows(done, columns=["run_id", "status"])
        failed = {i for i, s in zip(rows["run_id"].to_pylist(), rows["status"].to_pylist())
                  if s != "ok"}  # fmt: skip
    n_expected = n_done = n_todo = 0
    out = sys.stdout
    car_fields = tuple(f for f in campaign.vehicle_fields)
    if campaign.sensitivity is not None:
        car_fields += tuple(n.split(".", 1)[1] for n, _, _ in campaign.sensitivity.parameters
                            if n.startswith("vehicle.") and n.split(".", 1)[1] not in car_fields)
    show_mu = campaign.base_mu is not None
    extra = " ".join([*(["base_mu"] if show_mu else []), *car_fields])
    out.write(f"{'run_id':16}  {'arm':14}  {'v_ref_mps':>9}  {'ice_set':>7}  "
              f"{'state':6}  patches (axle:start_m+length_m@mu){'  ' + extra if extra else ''}\n")
    last_json, described = None, ""
    for r in run_source(campaign)():
        state = "failed" if r.run_id in failed else "done" if r.run_id in done else "todo"
        n_expected += 1
        n_done += state != "todo"
        n_todo += state != "done"
        if r.scenario_json is not last_json:  # the arms of a set share one scenario string
            last_json, scen = r.scenario_json, json.loads(r.scenario_json)
            fric, car = scen["friction"], scen.get("vehicle", {})
            described = " ".join(f"{p['axle']}:{p['start_m']:.2f}+{p['length_m']:.2f}@{p['mu']:g}"
                                 for p in fric["patches"]) or "-"  # fmt: skip
            values = ([f"{fric['base_mu']:.4g}"] if show_mu else []) + [
                f"{name}={car[name]:.6g}" for name in car_fields]  # fmt: skip
            described += ("  " + " ".join(values)) if values else ""
        out.write(f"{r.run_id:16}  {r.arm_name:14}  {r.v_ref_mps:9g}  {r.ice_set:7d}  "
                  f"{state:6}  {described}\n")
    points = len(campaign.vehicle_grid) * len(campaign.other_grid)
    grid = f" x {points} grid points" if points > 1 else ""
    typer.echo(f"{campaign.name}: {n_expected} runs ({campaign.sets} sets x "
               f"{len(campaign.v_ref_mps)} speeds x {len(campaign.arm_names)} arms{grid}), "
               f"{n_done} done, {n_todo} to run -> {folder}")  # fmt: skip
    if note:
        typer.echo(note)


@app.command()
def resume(
    folder: FolderArg,
    jobs: JobsOpt = None,
    retry_failed: RetryOpt = False,
    max_runs: MaxRunsOpt = None,
    backend: BackendOpt = "loky",
    scheduler: SchedulerOpt = None,
    jax_cache: JaxCacheOpt = None,
    run_timeout: RunTimeoutOpt = None,
    allow_code_change: AllowCodeChangeOpt = False,
) -> None:
    """Resume a campaign from its folder (the spec stored in its manifest): run what is left."""
    campaign = _load_folder(folder)
    _launch(campaign, folder.parent, jobs, extend=False, retry_failed=retry_failed,
            max_runs=max_runs, backend=backend, scheduler=scheduler,
            jax_cache=jax_cache, run_timeout=run_timeout,
            allow_code_change=allow_code_change)  # fmt: skip


@app.command()
def status(folder: FolderArg) -> None:
    """Runs done by status, arm and speed, what is left, damaged and quarantined run files."""
    from drifteval.campaign.aggregate import expected_runs, format_frame, status_table
    from drifteval.campaign.store import CampaignStore

    campaign = _load_folder(folder)
    store = CampaignStore(folder)
    expected = expected_runs(campaign, store)
    frame = _read_or_fail(folder, lambda: status_table(campaign, store, expected=expected))
    holder = store.lock_holder()
    state = (f"running (pid {holder.get('pid')} on {holder.get('host')} since "
             f"{holder.get('started_at')})" if holder else "not running")  # fmt: skip
    expected_n, left = int(frame.n_expected.sum()), int(frame.left.sum())
    statuses = [c for c in frame.columns if c not in ("arm", "controller", "v_ref_mps",
                                                      "n_expected", "left")]  # fmt: skip
    by_status = ", ".join(f"{s} {int(frame[s].sum())}" for s in statuses)
    typer.echo(f"{campaign.name}: {expected_n - left} of {expected_n} runs done ({by_status}), "
               f"{left} left; {state}")  # fmt: skip
    typer.echo(format_frame(frame, "text"))
    scan = store.scan()
    if scan.damaged:
        typer.echo(f"{len(scan.damaged)} damaged run file(s) counted as not done (the next "
                   f"launch moves them to {store.quarantine_dir} and reruns them): "
                   + ", ".join(p.name for p, _ in scan.damaged[:5])
                   + (" ..." if len(scan.damaged) > 5 else ""))  # fmt: skip
    if scan.quarantined:
        typer.echo(f"{scan.quarantined} damaged file(s) set aside in {store.quarantine_dir}")
    stray = len(store.done_ids() - set(expected["run_id"].to_pylist()))
    if stray:
        typer.echo(f"{stray} run file(s) in {store.runs_dir} are not runs of this spec")
    if left:
        typer.echo(f"resume with: drifteval resume {folder}")


def _read_or_fail(folder: Path, read):
    """``read()``; a store that does not read (a damaged part, a vanished file) is one line."""
    import duckdb
    import pyarrow as pa

    from drifteval.campaign.store import StoreError

    try:
        return read()
    except (OSError, pa.ArrowException, duckdb.Error, StoreError) as err:
        _error(f"FOLDER {folder} does not read ({' '.join(str(err).split())[:200]})")


def _expected_ids(campaign) -> list[str]:
    from drifteval.campaign.aggregate import expected_runs

    return expected_runs(campaign)["run_id"].to_pylist()


@app.command()
def table(
    folder: FolderArg,
    fmt: Annotated[str, typer.Option("--format", metavar="FORMAT",
                                     help=TABLE_FORMAT_HELP)] = "text",  # fmt: skip
) -> None:
    """The paper's Table I per (speed, controller): median mean and max |e - e_ref|, runs with
    max |beta| > 10 deg, runs that left the lane, runs done of runs expected."""
    from drifteval.campaign.aggregate import (TABLE_FORMATS, format_frame, summary_table,
                                              table_title)  # fmt: skip
    from drifteval.campaign.store import CampaignStore

    _check_format(fmt, TABLE_FORMATS)
    campaign = _load_folder(folder)
    frame = _read_or_fail(folder, lambda: summary_table(campaign, CampaignStore(folder)))
    title = table_title(campaign, frame) if fmt in ("text", "md") else None
    typer.echo(format_frame(frame, fmt, title=title))


@app.command()
def query(
    folder: FolderArg,
    sql: Annotated[str, typer.Argument(metavar="SQL", help="DuckDB SQL over the view 'runs' "
                                       "(one row per run) and 'traces' (every trace row, with "
                                       "run_id).")],  # fmt: skip
    fmt: Annotated[str, typer.Option("--format", metavar="FORMAT",
                                     help="Output format: text, csv or json.")] = "text",
) -> None:
    """Query the run rows with SQL, e.g. "SELECT controller, median(max_abs_lat_err_m) FROM runs
    WHERE v_ref_mps = 25 GROUP BY controller"."""
    from drifteval.campaign.aggregate import QUERY_FORMATS, format_frame
    from drifteval.campaign.query import QueryRefused, run_query
    from drifteval.campaign.store import CampaignStore

    _check_format(fmt, QUERY_FORMATS)
    if not (folder / "manifest.json").is_file():
        _load_folder(folder)  # the same messages as the other commands
    import duckdb

    try:
        frame = run_query(CampaignStore(folder), sql)
    except QueryRefused as err:
        _error(str(err))
    except duckdb.Error as err:
        _error(f"SQL {' '.join(str(err).split())}")
    typer.echo(format_frame(frame, fmt, digits=None))


# -- analysis, campaign figures and the report (issue 6) ------------------------------------------

analyze_app = typer.Typer(help="Analyses of stored runs.", no_args_is_help=True)
app.add_typer(analyze_app, name="analyze")


def _parse_range(option: str, text: Optional[str]) -> Optional[tuple[float, float]]:
    """``S0:S1`` in metres of s, S0 < S1."""
    if text is None:
        return None
    try:
        lo, hi = (float(x) for x in text.split(":"))
    except ValueError:
        fail(option, f"must be S_START:S_END in m, e.g. 415:520 (got {text!r})")
    if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
        fail(option, f"must have S_START < S_END (got {text!r})")
    return (lo, hi)


def _read_traces(paths: list[Path]) -> dict[str, tuple[Any, Any]]:
    """label -> (trace, scenario) for each file; the label is the controller name (upper case),
    or the file name when two files share a controller. All must share road and ice."""
    from drifteval.sim.closed_loop import read_trace

    loaded = []
    for path in paths:
        if path.suffix.lower() != ".parquet" or not path.is_file():
            fail("TRACE", f"is not a .parquet file (got {str(path)!r})")
        try:
            frame, scenario_obj = read_trace(path)
        except Exception as err:  # noqa: BLE001 - any unreadable file is bad input here
            fail("TRACE", f"{str(path)!r} is not a drifteval trace ({' '.join(str(err).split())})")
        loaded.append((path, frame, scenario_obj))
    names = [str(f.attrs.get("controller") or p.stem).upper() for p, f, _ in loaded]
    labels = [n if names.count(n) == 1 else f"{n} ({p.stem})"
              for n, (p, _, _) in zip(names, loaded)]
    first = loaded[0][2]
    for path, _, sc in loaded[1:]:
        if sc.friction != first.friction or sc.road != first.road:
            fail("TRACE", f"{str(path)!r} has other ice patches or another road than "
                          f"{str(loaded[0][0])!r}; compare runs of the same scenario")
    return {label: (frame, sc) for label, (_, frame, sc) in zip(labels, loaded)}


@analyze_app.command("stability")
def analyze_stability_cmd(
    traces: Annotated[list[Path], typer.Argument(
        metavar="TRACE...", help="One or more traces of the same scenario ('simulate --trace "
                                 "--trace-every 1' for 50 Hz), e.g. an MPC and an ESC run.")],
    output: Annotated[Optional[Path], typer.Option(
        "--output", "-o", help="Write the per-step table (all traces, column 'label') to this "
                               ".parquet file.")] = None,
    plot: Annotated[Optional[Path], typer.Option(
        help="Figure of max Re(eig), d rdot/d delta, d betadot/d delta against s (.png or "
             ".svg).")] = None,
    window: Annotated[Optional[str], typer.Option(
        metavar="S0:S1", help="Stretch of s to summarise and plot; default: from the first "
                              "rear-axle patch to 105 m after it (S2: 415:520), else the whole "
                              "run.")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print the summary as JSON.")] = False,
) -> None:
    """Local stability and steering authority along a run (paper Sec. VI-A): the single-track
    model linearised at every logged state and input, with the friction under each axle.
    Largest Re(eig) of A over [r, beta, V, dFz, omega_f, omega_r] (> 0: locally unstable), and
    d rdot/d delta, d betadot/d delta. Prints how long each run is unstable and which has the
    larger steering authority where."""
    if output is not None and output.suffix.lower() != ".parquet":
        fail("--output", f"must end in .parquet (got {str(output)!r})")
    if plot is not None:
        _check_figure_path("--plot", plot)
    s_window = _parse_range("--window", window)
    loaded = _read_traces(traces)
    import pandas as pd

    from drifteval.analysis import stability

    tables = {label: stability.stability_table(frame, sc) for label, (frame, sc) in loaded.items()}
    scenario_obj = next(iter(loaded.values()))[1]
    if s_window is None:
        s_all = pd.concat([t["s_m"] for t in tables.values()])
        s_window = stability.default_window(scenario_obj, float(s_all.min()), float(s_all.max()))
    summary = stability.summarise(tables, s_window)
    if output is not None:
        import os

        output.parent.mkdir(parents=True, exist_ok=True)
        frame = pd.concat([t.assign(label=label) for label, t in tables.items()],
                          ignore_index=True)  # fmt: skip
        tmp = output.with_name(f".{output.name}.{os.getpid()}.tmp")
        frame.to_parquet(tmp, index=False)
        os.replace(tmp, output)
    if plot is not None:
        from drifteval.plots.compare import plot_stability
        from drifteval.plots.road import save_figure

        pad = 0.1 * (s_window[1] - s_window[0])
        fig = plot_stability(tables, scenario_obj, (s_window[0] - pad, s_window[1] + pad))
        save_figure(fig, plot)
    typer.echo(json.dumps(summary, indent=1) if as_json else stability.format_summary(summary))
    if not as_json:
        for what, path in (("table", output), ("figure", plot)):
            if path is not None:
                typer.echo(f"{what}: {path}")


@plot_app.command("compare")
def plot_compare_cmd(
    traces: Annotated[list[Path], typer.Argument(
        metavar="TRACE...", help="Traces of the same scenario, e.g. an MPC and an ESC run.")],
    output: Annotated[Path, typer.Option(
        "--output", "-o", help="Figure file, .png or .svg.")] = Path("compare.png"),
    layout: Annotated[str, typer.Option(
        metavar="LAYOUT", help="Panels: compare (V, e - e_ref, beta, r, delta), s1 (V, "
                               "e - e_ref, delta, torques) or s2 (all six).")] = "compare",
    s_range: Annotated[Optional[str], typer.Option(
        "--range", metavar="S0:S1", help="Only this stretch of s, e.g. 405:530.")] = None,
) -> None:
    """Overlay runs of the same scenario against s (MPC blue, ESC orange), ice shaded; with
    one trace, the paper's single-run layouts (--layout s1 or s2)."""
    from drifteval.plots.compare import LAYOUTS

    _check_figure_path("--output", output)
    if layout not in LAYOUTS:
        fail("--layout", f"must be one of {', '.join(LAYOUTS)} (got {layout!r})")
    rng = _parse_range("--range", s_range)
    loaded = _read_traces(traces)
    from drifteval.plots.compare import plot_runs
    from drifteval.plots.road import save_figure

    scenario_obj = next(iter(loaded.values()))[1]
    title = f"{scenario_obj.kind.upper()}, {scenario_obj.v_ref_mps:g} m/s"
    fig = plot_runs({k: v[0] for k, v in loaded.items()}, scenario_obj, layout, rng, title)
    save_figure(fig, output)
    typer.echo(f"figure: {output}")


def _campaign_folder_or_fail(folder: Path) -> None:
    """A results folder with a readable manifest and its spec, else one line and exit 2."""
    from drifteval.campaign.launch import CampaignError, load_folder_campaign
    from drifteval.campaign.spec import SpecError

    if not folder.is_dir():
        fail("FOLDER", f"is not a directory (got {str(folder)!r})")
    try:
        load_folder_campaign(folder)
    except (CampaignError, SpecError) as err:
        fail("FOLDER", " ".join(str(err).split()))
    except (OSError, ValueError, KeyError) as err:
        fail("FOLDER", f"{folder} has an unreadable manifest.json ({err})")


@plot_app.command("campaign")
def plot_campaign_cmd(
    folder: Annotated[Path, typer.Argument(metavar="FOLDER", help="A campaign results folder, "
                                           "e.g. results/paper-table1.")],  # fmt: skip
    output: Annotated[Path, typer.Option(
        "--output", "-o", metavar="DIR", help="Folder for the figures.")] = Path("figures"),
    formats: Annotated[str, typer.Option(
        "--format", metavar="png,svg", help="Comma-separated figure formats.")] = "png,svg",
) -> None:
    """All campaign figures: box plots of mean and max |e - e_ref| and max |beta| per arm at each
    speed (the paper's Monte Carlo figure) and across speeds, each arm against the baseline on
    the same ice sets, max |e - e_ref| against the rear patch length (S3: clearance and
    off-road against the oncoming car's parameters)."""
    fmts = tuple(f.strip().lower() for f in formats.split(",") if f.strip())
    if not fmts or any(f not in ("png", "svg") for f in fmts):
        fail("--format", f"must be png, svg or png,svg (got {formats!r})")
    if output.exists() and not output.is_dir():
        fail("--output", f"must be a folder (got the file {str(output)!r})")
    _campaign_folder_or_fail(folder)
    from drifteval.analysis.stats import load_manifest, load_runs, ok_runs
    from drifteval.plots.campaign import write_campaign_figures

    runs = load_runs(folder)
    if not len(ok_runs(runs)):
        fail("FOLDER", f"{folder} has no finished ok runs yet")
    for path in write_campaign_figures(runs, output, fmts, spec=load_manifest(folder)):
        typer.echo(f"figure: {path}")


@app.command("report")
def report_cmd(
    folder: Annotated[Path, typer.Argument(metavar="FOLDER", help="A campaign results folder, "
                                           "e.g. results/paper-table1.")],  # fmt: skip
    output: Annotated[Path, typer.Option(
        "--output", "-o", help="The HTML page; outlier trace figures go to <stem>_files/ next "
                               "to it.")] = Path("report.html"),
    outliers: Annotated[int, typer.Option(
        metavar="N", help="How many outlier runs (largest max |e - e_ref|) to list.")] = 10,
    trace_figures: Annotated[bool, typer.Option(
        help="Draw the outliers' trace figures (needs the stored traces).")] = True,
) -> None:
    """One self-contained HTML page of a campaign: spec, provenance, Table I (S3: collisions),
    box plots, bootstrap 95% CIs of the medians, binomial CIs of the counts, Wilcoxon
    signed-rank tests of every arm against the baseline on the same ice sets (Holm-corrected),
    the outlier runs with their trace figures, the failed runs."""
    if output.suffix.lower() not in (".html", ".htm"):
        fail("--output", f"must end in .html (got {str(output)!r})")
    if outliers < 0:
        fail("--outliers", f"must be >= 0 (got {outliers})")
    _campaign_folder_or_fail(folder)
    from drifteval.analysis.report import build_report

    path = build_report(folder, output, n_outliers=outliers, trace_figures=trace_figures)
    typer.echo(f"report: {path}")


def main() -> None:
    """Console-script entry point ``drifteval``."""
    try:
        app(prog_name="drifteval")
    except SystemExit as exc:
        if exc.code == 130:
            # Interrupted campaign: every result is already stored and the lock released. Skip
            # the interpreter's teardown, where loky can deadlock on a lock that the
            # KeyboardInterrupt left held.
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(130)
        raise


if __name__ == "__main__":
    sys.exit(main())
