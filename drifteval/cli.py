"""Command line: ``drifteval simulate | road | demo | plot trace``.

One :class:`typer.Typer` app with a sub-app per command group (``plot``; later ``bench`` and
``analyze``). Heavy imports (JAX models, pandas, matplotlib) happen inside the commands, so
``--help`` stays quick. Bad input is one line on stderr, ``Error: --OPTION ...``, exit code 2,
never a traceback (:func:`fail`).
"""

from __future__ import annotations

import json
import math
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

SCENARIOS = ("s1", "s2")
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


def _simulate(scenario_obj, controller: str, trace_path: Path | None, as_json: bool,
              trace_every: int) -> None:
    from drifteval.control.registry import CONTROLLERS
    from drifteval.sim.closed_loop import run, write_trace

    if controller not in CONTROLLERS:
        fail("--controller", f"must be one of {', '.join(CONTROLLERS)} (got {controller!r})")
    outcome = run(scenario_obj, controller, trace_every=trace_every)
    row = _metrics_row(outcome, scenario_obj, controller)
    if trace_path is not None:
        write_trace(trace_path, outcome.trace, scenario_obj, metrics=row, controller=controller)
    if as_json:
        typer.echo(json.dumps(row, allow_nan=False))
    else:
        patches = ", ".join(f"{p.axle}:{p.start_m:g}:{p.length_m:g}" for p in scenario_obj.patches)
        title = (f"{controller.upper()} on {scenario_obj.kind.upper()} at "
                 f"{scenario_obj.v_ref_mps:g} m/s, ice: {patches or 'none'}")
        message = f"{outcome.status}: {outcome.message}"
        if trace_path is not None:
            message += f"\ntrace: {trace_path}"
        _print_table(row, title, message)


# -- commands -------------------------------------------------------------------------------------


@app.command()
def simulate(
    scenario: Annotated[str, typer.Option(
        metavar="s1|s2",
        help="Scenario: s1 (too fast for the curves, V_ref 32 m/s, snow) or s2 (ice patches, "
             "V_ref 25 m/s).")] = "s2",
    controller: Annotated[str, typer.Option(
        metavar="NAME", help="Controller: esc (lane keeping + cruise control with ESC) or mpc "
                             "(the drift-capable nonlinear MPC).")] = "esc",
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
) -> None:
    """Simulate one closed-loop run (800 m, stop at |e| > 20 m) and print its metrics.

    Lateral errors are |e - e_ref| of the centre of mass from the centre of the right lane; 'departed' means it exceeded half a lane (1.85 m); 'max_off_road_m' is the farthest a body corner got beyond a road edge. Metrics use every 1 ms plant step.
    """
    scenario_obj = _scenario_from_options(scenario, speed, ice, no_ice)
    if trace_every < 1:
        fail("--trace-every", f"must be >= 1 (got {trace_every})")
    if trace is not None and trace.suffix.lower() != ".parquet":
        fail("--trace", f"must end in .parquet (got {str(trace)!r})")
    _simulate(scenario_obj, controller, trace, as_json, trace_every)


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
def demo() -> None:
    """Run ESC on S2 at 25 m/s with the paper's ice patches and print its metrics."""
    from drifteval.scenario.scenarios import make_scenario

    _simulate(make_scenario("s2", 25.0), "esc", None, False, 5)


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


def main() -> None:
    """Console-script entry point ``drifteval``."""
    app(prog_name="drifteval")


if __name__ == "__main__":
    sys.exit(main())
