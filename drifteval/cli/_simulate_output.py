"""What ``drifteval simulate`` prints and writes of one run: its row (the scenario, the
controller and the run's metrics) as a metric/value table or one JSON object, its status line,
and the trace file with that row in its metadata."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from drifteval.cli._inputs import belief_columns, writing
from drifteval.scenario.scenarios import Scenario


def print_run(outcome, scenario: Scenario, controller: str, trace: Path | None,
              as_json: bool) -> None:
    """Print the run ``outcome`` of ``controller`` on ``scenario`` (one JSON object with
    ``as_json``), writing its trace to ``trace`` first if given (bad paths name ``--trace``)."""
    import pandas as pd

    from drifteval._io import json_safe
    from drifteval.campaign.aggregate import format_frame
    from drifteval.scenario.options import describe_scenario
    from drifteval.sim.closed_loop import write_trace

    row = {"scenario": scenario.kind, "controller": controller,
           "v_ref_mps": scenario.v_ref_mps, **belief_columns(scenario),
           **json_safe(outcome.metrics)}
    if trace is not None:
        with writing("--trace", trace):
            write_trace(trace, outcome.trace, scenario, metrics=row, controller=controller)
    if as_json:
        typer.echo(json.dumps(row, allow_nan=False))
        return
    typer.echo(f"{controller} on {describe_scenario(scenario)}")
    typer.echo(format_frame(pd.DataFrame({"metric": list(row), "value": list(row.values())}),
                            "text"))
    typer.echo(f"{outcome.status}: {outcome.message}" + (f"\ntrace: {trace}" if trace else ""))
