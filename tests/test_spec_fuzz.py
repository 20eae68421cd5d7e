"""Property-based fuzzing of campaign specs (hypothesis): any mutation of a valid spec is either
accepted or refused with one SpecError line naming the file; never another exception, never a
traceback, and a refused `run` writes nothing."""

import json
import math
import tomllib
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from drifteval.campaign.expand import iter_runs
from drifteval.campaign.spec import SpecError, parse_campaign
from drifteval.cli import app

REPO = Path(__file__).resolve().parent.parent
BASE = """
[campaign]
name = "fuzz"
seed = 3
trace_every = 5

[scenario]
kind = "s3"
distance_m = 300
base_mu = { uniform = [0.35, 0.45] }

[ice]
sets = 3
mu = 0.1
patches = [ { axle = "rear", start_m = { uniform = [250, 300] }, length_m = { uniform = [5, 15] } } ]

[other]
ice_s_m = [480, 500]
ice_length_m = { uniform = [10, 30] }

[vehicle]
C_r = { normal = [120e3, 5e3], clip = [100e3, 140e3] }
m = [1900, 2048]

[arms.esc-soft]
controller = "esc"
options = { k_lk_radpm = 0.04, engine_restore_Nm_per_s = inf }

[controller.mpc]
W_e = 5.0

[grid]
controller = ["mpc", "esc-soft", "esc"]
v_ref_mps = [20, 25]

[report]
baseline = "esc"
"""
VALID = tomllib.loads(BASE)


def _toml_value(v):
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, int):
        return str(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{json.dumps(k)} = {_toml_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(v)


def to_toml(doc: dict) -> str:
    lines = []
    for section, body in doc.items():
        if not isinstance(body, dict):
            lines.append(f"{json.dumps(section)} = {_toml_value(body)}")
            continue
        lines.append(f"[{json.dumps(section)}]")
        lines += [f"{json.dumps(k)} = {_toml_value(v)}" for k, v in body.items()]
    return "\n".join(lines) + "\n"


def test_the_serializer_round_trips_the_base_spec():
    assert tomllib.loads(to_toml(VALID)) == VALID
    parse_campaign(to_toml(VALID))


scalars = st.one_of(
    st.integers(-10**20, 10**20), st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0, 1, -1, 0.0, 1e300, -1e-300, 25, 100, 1000, 0.4, 0.1]),
    st.text(max_size=12), st.sampled_from(["", "mpc", "esc", "s2", "s3", "rear", "smoke\n",
                                           "../x", "uniform", "pkg.mod:f", "esc-soft"]),
    st.booleans(),
)
values = st.recursive(scalars, lambda inner: st.one_of(
    st.lists(inner, max_size=4),
    st.dictionaries(st.sampled_from(["uniform", "normal", "clip", "low", "x"]), inner, max_size=2),
), max_leaves=6)


def _paths(doc, prefix=()):
    for k, v in doc.items():
        yield (*prefix, k)
        if isinstance(v, dict):
            yield from _paths(v, (*prefix, k))
        elif isinstance(v, list):
            for i, x in enumerate(v):
                yield (*prefix, k, i)
                if isinstance(x, dict):
                    yield from _paths(x, (*prefix, k, i))


PATHS = list(_paths(VALID))


@st.composite
def mutated(draw):
    doc = json.loads(json.dumps(VALID, default=str).replace("Infinity", "1e999"))
    doc["arms"]["esc-soft"]["options"]["engine_restore_Nm_per_s"] = math.inf
    for _ in range(draw(st.integers(1, 3))):
        path = draw(st.sampled_from(PATHS))
        parent = doc
        try:
            for key in path[:-1]:
                parent = parent[key]
            leaf = path[-1]
            action = draw(st.sampled_from(["replace", "replace", "delete", "add"]))
            if action == "replace":
                parent[leaf] = draw(values)
            elif action == "delete":
                del parent[leaf]
            elif isinstance(parent, dict):
                parent[draw(st.sampled_from(["extra", "seeed", "C_x", "mu", "preset"]))] = draw(values)
        except (KeyError, IndexError, TypeError):
            continue
    return doc


COUNTS = {"accepted": 0, "rejected": 0}


# Derandomized: the same examples on every machine and run, so a fresh clone (no example
# database) meets what the last run met; FUZZ_EXAMPLES widens the search by hand.
@settings(max_examples=int(__import__("os").environ.get("FUZZ_EXAMPLES", 400)), deadline=None,
          suppress_health_check=list(HealthCheck), derandomize=True)
@given(mutated())
def test_any_mutation_is_accepted_or_one_spec_error(doc):
    try:
        text = to_toml(doc)
        tomllib.loads(text)
    except (TypeError, tomllib.TOMLDecodeError, ValueError):
        return  # not expressible as TOML: nothing to test
    try:
        campaign = parse_campaign(text, "f.toml")
    except SpecError as err:
        message = str(err)
        assert message.startswith("f.toml: ") and "\n" not in message.rstrip("\n") or "\\n" in message
        COUNTS["rejected"] += 1
        return
    COUNTS["accepted"] += 1
    runs = iter_runs(campaign)  # an accepted spec expands without error
    for _, run in zip(range(5), runs):
        assert run.scenario.kind == campaign.kind


@settings(max_examples=25, deadline=None, suppress_health_check=list(HealthCheck),
          derandomize=True)
@given(mutated())
def test_a_refused_run_writes_nothing_and_prints_one_line(tmp_path_factory, doc):
    try:
        text = to_toml(doc)
        tomllib.loads(text)
    except (TypeError, tomllib.TOMLDecodeError, ValueError):
        return
    tmp = tmp_path_factory.mktemp("fuzz")
    spec = tmp / "f.toml"
    spec.write_text(text)
    results = tmp / "results"
    try:
        parse_campaign(text, str(spec))
        return  # accepted specs would start simulating: covered by the parse-level test
    except SpecError:
        pass
    result = CliRunner().invoke(app, ["run", str(spec), "--results", str(results)])
    assert result.exit_code == 2, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("Error: "), result.stderr
    assert "Traceback" not in result.output
    assert not results.exists() or not any(results.rglob("*"))


def test_fuzzing_reached_both_outcomes():
    """Run after the fuzz test in this module: it explored accepted and rejected specs."""
    if COUNTS["accepted"] + COUNTS["rejected"] == 0:
        pytest.skip("the fuzz test did not run in this session")
    print(f"\nspec fuzzing: {COUNTS}")
    assert COUNTS["accepted"] > 0 and COUNTS["rejected"] > 0
