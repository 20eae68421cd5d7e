"""S3's escape sides compared by their optimal costs: a figure of
:func:`drifteval.analysis.s3_sides.compare_sides`' results.

- :func:`plot_costs`: the cost of eq. (5) of the best left and the best right plan, and of the
  plan the MPC sent, against the time since the threat appeared; one panel per car.

Same sizes and fonts as :mod:`drifteval.plots.compare`. Works headless: pyplot is imported
inside the function.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from drifteval.plots.compare import RC

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from drifteval.analysis.s3_sides import SidesResult

SIDE_COLOURS = {"left": "tab:red", "right": "tab:green"}


def plot_costs(results: dict[str, SidesResult]) -> Figure:
    """The best left and right costs over the window after the decision, one panel per car
    (``results``: label -> result; an empty label takes the result's vehicle preset). Log
    scale: the two sides' costs differ by orders of magnitude."""
    import matplotlib.pyplot as plt

    with plt.rc_context(RC):
        fig, axes = plt.subplots(1, len(results), figsize=(3.5 * len(results), 2.4),
                                 layout="constrained", squeeze=False)
        for ax, (label, res) in zip(axes[0], results.items()):
            t = res.table
            for side, colour in SIDE_COLOURS.items():
                sel = t[t["side"] == side]
                ax.plot(sel["t_s"] - res.t_decision_s, sel["cost"], "o-", ms=3, color=colour,
                        label=f"best {side}")
            sel = t[t["side"] == "left"]
            ax.plot(sel["t_s"] - res.t_decision_s, sel["mpc_plan_cost"], "k:", lw=0.8,
                    label="MPC's plan (RTI)")
            ax.set_yscale("log")
            ax.set_xlabel("t - t_decision [s]")
            ax.set_ylabel("OCP cost")
            ax.set_title(label or res.vehicle_preset)
            ax.legend(frameon=False)
    return fig
