"""The ``drifteval`` command: a thin face over the layers, one module per command group.

==============  ====================================================  =====================
module          commands                                              calls
==============  ====================================================  =====================
simulate        ``simulate``, ``road``, ``demo``                      ``sim``, ``scenario``
campaign        ``run``, ``resume``, ``status``, ``table``, ``query``  ``campaign``
check           ``check``                                             ``campaign.check``
failures        ``estimate``, ``failures``                            ``analysis.adaptive``
controllers     ``controllers``                                       ``control.registry``
analyze         ``analyze stability | grid | sides``, ``report``      ``analysis``
plot            ``plot trace | snapshots | compare | campaign``       ``plots``
bench           ``bench plant | mpc | store``                         ``bench``
study           ``sensitivity``, ``calibrate``                        ``analysis``
==============  ====================================================  =====================

Each command parses its options (typer checks choices, numbers and paths), calls one domain
function and prints what it returns; bad input is one line on stderr, exit code 2
(:mod:`drifteval.cli._common`). Heavy imports (JAX models, pandas, matplotlib) happen inside the
commands. A new command group is a module with an ``app = App(...)``, added below.
"""

from __future__ import annotations

import os
import sys

from drifteval.cli import (analyze, bench, campaign, check, controllers, failures, plot,
                           simulate, study)
from drifteval.cli._common import App

app = App(name="drifteval", help="Monte Carlo evaluation of drift-capable vehicle control in winter driving "
               "(Weiss et al., TRI): single closed-loop runs, seeded campaigns of thousands of "
               "runs on local workers or a Dask cluster, controllers from plugins, Table I, "
               "figures, statistics and an HTML report.")
app.add_typer(simulate.app)
app.add_typer(controllers.app)
app.add_typer(campaign.app)
app.add_typer(check.app)
app.add_typer(failures.app)
app.add_typer(analyze.report_app)
app.add_typer(study.app)
app.add_typer(plot.app, name="plot")
app.add_typer(analyze.app, name="analyze")
app.add_typer(bench.app, name="bench")


def main() -> None:
    """Console-script entry point ``drifteval``."""
    from drifteval import _precompiled

    try:
        _precompiled.mode()  # a bad environment is bad input, before any command runs
    except _precompiled.ModeError as err:
        sys.stderr.write(f"Error: {err}\n")
        sys.exit(2)
    try:
        app(prog_name="drifteval")
    except SystemExit as exc:
        if exc.code == 130:
            # Interrupted campaign: every result is already stored and the lock released. Skip
            # the interpreter's teardown, where a lock the KeyboardInterrupt left held (in a
            # pool's or joblib's threads) can deadlock it.
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(130)
        raise
