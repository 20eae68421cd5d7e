"""Which runs failed, and how near the others came: the runs of a campaign folder ranked by their
failure margin (the spec's ``[failure]`` event, :func:`drifteval.sim.metrics.failure_margin`),
with the values of the spec's random parameters each ran with; and those runs as a plain
campaign spec of fixed sets (``[[fixed_sets]]``), which runs the same scenarios again for any
arms: "does the ESC fail on the MPC's worst ice?".

A run's parameters are read from its row (``patch<j>_length_m``, ``vehicle_<field>``,
``loop_latency_s``, ..., :data:`ROW_COLUMN`), so any campaign can be listed, whether its sets
were drawn, designed, searched or estimated over. The exported spec keeps the campaign's seed,
car, road, loop and arms; each fixed set gives every random parameter's value, and with a
[loop] the set's noise seed (``loop.seed``), so each of its scenarios is the listed run's, bit
for bit (its run ids differ: a run id holds its set's index).
"""

from __future__ import annotations

import json
import math
import re
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from drifteval.campaign.expand import LOOP_SEED
from drifteval.campaign.spec import Campaign
from drifteval.campaign.store import CampaignStore
from drifteval.sim.metrics import EVENTS, failure_margin

CLOSEST = 10  # the closest calls listed beside the failures (the lowest non-negative margins)
_PATCH = re.compile(r"ice\.patches\[(\d+)\]\.(start_m|length_m|mu|side)")


def row_column(name: str) -> str:
    """The row column that holds the random parameter ``name``."""
    match = _PATCH.fullmatch(name)
    if match:
        return f"patch{match[1]}_{match[2]}"
    if name == "scenario.base_mu":
        return "base_mu"
    if name == LOOP_SEED:
        return "loop_seed"
    return name.replace(".", "_")  # vehicle.m -> vehicle_m, loop.noise.e_m -> loop_noise_e_m


def ranked_runs(campaign: Campaign, store: CampaignStore, *,
                closest: int = CLOSEST) -> list[dict[str, Any]]:
    """The runs whose failure margin is negative, and the ``closest`` lowest others, lowest
    margin first: each with its id, arm, speed, grid point, set, status, margin, whether it
    failed, and its parameters (``{name: value}``; ``loop.seed`` with a [loop])."""
    names = [name for name, _ in campaign.random_parameters()]
    if campaign.has_loop:
        names.append(LOOP_SEED)
    columns = ["run_id", "arm", "v_ref_mps", "grid_point", "ice_set", "status",
               "max_abs_beta_deg", *(c for c, _ in EVENTS.values()),
               *(row_column(n) for n in names)]
    rows = store.read_rows(columns=columns).to_pylist()
    events = tuple(campaign.failure.events)
    ranked = []
    for row in rows:
        has_margins = all(EVENTS[e][0] in row for e in events)  # old rows have none
        margin = failure_margin(row, events) if has_margins else math.nan
        if not math.isfinite(margin):
            continue  # a run with no metrics: nothing to rank
        ranked.append({"run_id": row["run_id"], "arm": row.get("arm"),
                       "v_ref_mps": row.get("v_ref_mps"), "grid_point": row.get("grid_point") or "",
                       "ice_set": row.get("ice_set"), "status": row.get("status"),
                       "margin": margin, "failed": margin < 0.0,
                       "parameters": {n: row.get(row_column(n)) for n in names}})
    ranked.sort(key=lambda r: (r["margin"], r["run_id"]))
    failed = [r for r in ranked if r["failed"]]
    return failed + [r for r in ranked if not r["failed"]][:closest]


def fixed_sets_of(runs: list[dict[str, Any]]) -> list[dict[str, float]]:
    """The distinct parameter values of ``runs``, in their order: one fixed set each."""
    seen, out = set(), []
    for run in runs:
        values = {k: (int(v) if k == LOOP_SEED else v if isinstance(v, str) else float(v))
                  for k, v in run["parameters"].items() if v is not None}
        key = json.dumps(values, sort_keys=True)
        if key not in seen:
            seen.add(key)
            out.append(values)
    return out


def export_spec(campaign: Campaign, runs: list[dict[str, Any]], *, name: str | None = None) -> str:
    """A plain campaign spec (TOML) whose sets are the ``runs``' parameters: the campaign's own
    spec without ``[search]``, ``[estimate]`` and ``[ice] sets``, with ``[[fixed_sets]]``; the
    road's knots written out where the spec read them from a file."""
    if not runs:
        raise ValueError("no runs to export: the folder has no run with a failure margin")
    raw = tomllib.loads(campaign.text)
    for section in ("search", "estimate", "sensitivity"):
        raw.pop(section, None)
    raw.setdefault("ice", {}).pop("sets", None)
    raw.setdefault("campaign", {})["name"] = name or f"{campaign.name}-failures"
    description = (f"the {len(runs)} runs of {campaign.name} with the lowest failure margins, "
                   "as fixed sets")
    raw["campaign"]["description"] = description
    if "road" in raw and "knots_file" in raw["road"]:
        road = dict(raw["road"])
        road.pop("knots_file")
        road["knots"] = [[float(s), float(k)] for s, k in
                         zip(campaign.road.knots_s, campaign.road.knots_kappa)]
        raw["road"] = road
    raw["fixed_sets"] = fixed_sets_of(runs)
    return (f"# Exported by drifteval failures from {campaign.name}: {description}.\n"
            + to_toml(raw))


# -- a TOML writer for the spec's shapes (tables of values, inline tables and arrays) ---------


def to_toml(data: dict[str, Any]) -> str:
    """``data`` (a parsed spec: top-level tables, arrays of tables) as TOML that reads back to
    it: each top-level table a ``[table]`` (``[[name]]`` for an array of tables), nested tables
    as inline tables."""
    out = []
    for key, value in data.items():
        if isinstance(value, dict):
            out.append(f"[{_key(key)}]")
            out += [f"{_key(k)} = {_value(v)}" for k, v in value.items()]
        elif isinstance(value, list) and value and all(isinstance(v, dict) for v in value):
            for table in value:
                out.append(f"\n[[{_key(key)}]]")
                out += [f"{_key(k)} = {_value(v)}" for k, v in table.items()]
        else:
            out.insert(0, f"{_key(key)} = {_value(value)}")
        out.append("")
    return "\n".join(out)


def _key(key: str) -> str:
    return key if re.fullmatch(r"[A-Za-z0-9_-]+", key) else json.dumps(key)


def _value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, (float, np.floating)):
        value = float(value)
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, dict):
        return "{ " + ", ".join(f"{_key(k)} = {_value(v)}" for k, v in value.items()) + " }"
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {type(value).__name__} as TOML: {value!r}")


def write_export(path: Path, text: str) -> None:
    from drifteval._io import atomic_write

    atomic_write(path, lambda f: f.write(text.encode()))
