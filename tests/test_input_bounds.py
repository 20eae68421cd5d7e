"""Bounds where a later step would fail: a spec (or ``simulate --road``) that would build a road
too long for its centreline table, read a knots file without end, draw a latency that rounds
onto its bound, or delay a command past the run's end is refused at the check, in one line that
names the key, the value and what is allowed, with exit code 2 and nothing written. And what the
check accepts, every run of it can build: each draw, rounded as the runs round it, is a loop."""

from __future__ import annotations

import math
import os

import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from drifteval.campaign.expand import iter_runs, loop_config
from drifteval.campaign.spec import SpecError, parse_campaign
from drifteval.cli import app
from drifteval.scenario.loop import MAX_LATENCY_S, LoopConfig, LoopError, round_latency
from drifteval.scenario.road import MAX_KNOTS_FILE_BYTES, road_from_knots
from drifteval.scenario.road_geometry import MAX_ROAD_LENGTH_M, TABLE_STEP_M, Road, RoadError

runner = CliRunner()

SPEC = """
[campaign]
name = "bounds"
seed = 5
[scenario]
kind = "s2"
distance_m = 300
{scenario}
{road}
[ice]
sets = 3
patches = [ {{ axle = "both", start_m = 100, length_m = 20 }} ]
[grid]
controller = ["esc"]
v_ref_mps = [{speed}]
{loop}
"""


def spec(road: str = "", loop: str = "", scenario: str = "", speed: float = 20) -> str:
    return SPEC.format(road=road, loop=loop, scenario=scenario, speed=speed)


def _straight(length: float) -> str:
    return f'[road]\nsegments = [{{ kind = "straight", length_m = {length!r} }}]'


BAD = {  # name -> (spec, key, words of the message)
    "a 1e12 m straight": (spec(road=_straight(1e12)), "[road].segments[0].length_m",
                          "1e+12 m long, more than the longest road allowed, 200000 m"),
    "a 1e300 m road": (spec(road="[road]\nknots = [[0, 0], [1e300, 0]]"), "[road].knots[1].s_m",
                       "1e+300 m long, more than the longest road allowed"),
    "segments beyond the longest road": (
        spec(road='[road]\nsegments = [{ kind = "straight", length_m = 150000 }, '
                  '{ kind = "straight", length_m = 60000 }]'),
        "[road].segments[1].length_m", "210000 m long"),
    "knots closer than a float's rate": (
        spec(road="[road]\nknots = [[0, 0], [1e-320, 0.01], [900, 0.01]]"),
        "[road].knots[1].s_m", "too close for the curvature to change by 0.01 1/m"),
    "/dev/zero as the knots file": (spec(road='[road]\nknots_file = "/dev/zero"'),
                                    "[road].knots_file", "'/dev/zero' is a device, not a regular "
                                                         "file"),
    "a folder as the knots file": (spec(road='[road]\nknots_file = "."'), "[road].knots_file",
                                   "is a folder, not a regular file"),
    "a latency that rounds to 1 s": (
        spec(loop="[loop]\nlatency_s = { uniform = [0.9994, 0.99999] }"), "[loop].latency_s",
        "must lie in [0, 1) s over its whole support once rounded to the 1 ms plant step: a "
        "draw of 0.99999 s runs as 1 s"),
    "a rounded latency and its jitter past 1 s": (
        spec(loop="[loop]\nlatency_s = { uniform = [0, 0.9986] }\n"
                  "jitter_s = { uniform = [0, 0.0012] }"),
        "[loop].jitter_s", "must stay below 1 s, got 0.999 + up to 0.0012"),
    "a screened latency that rounds to 1 s": (
        spec().replace("[ice]\nsets = 3\n", "[ice]\n")
        + '[sensitivity]\ntrajectories = 2\nlevels = 4\n'
          'parameters = { "loop.latency_s" = [0.5, 0.99999] }\n',
        "[sensitivity].parameters.'loop.latency_s'", "a draw of 0.99999 s runs as 1 s"),
    "a latency longer than the run": (
        spec(scenario="max_time_s = 0.5", loop="[loop]\nlatency_s = { uniform = [0.1, 0.6] }"),
        "[loop].latency_s", "can delay a command by 0.6 s, not shorter than the run's time "
                            "limit 0.5 s"),
    "a run longer than any run may last": (
        spec(speed=0.01), "[scenario].max_time_s",
        "4 distance_m / v_ref_mps) = 120000 s, more than a run may (3600 s"),
}


@pytest.mark.parametrize("name", BAD)
def test_a_bound_a_later_step_would_break_is_one_line_exit_2_and_nothing_written(name, tmp_path):
    text, key, words = BAD[name]
    path = tmp_path / "c.toml"
    path.write_text(text)
    results = tmp_path / "results"
    for extra in (["--dry-run"], ["--jobs", "1"]):
        out = runner.invoke(app, ["run", str(path), "--results", str(results), *extra])
        assert out.exit_code == 2, out.output
        line = out.stderr.strip()
        assert "\n" not in line and line.startswith(f"Error: {path}: {key}: "), line
        assert words in line, line
        assert not results.exists()  # no folder, not even an empty one


def test_a_fifo_or_an_oversized_knots_file_is_refused_without_reading_it(tmp_path):
    fifo = tmp_path / "road.fifo"
    os.mkfifo(fifo)  # opening it to read would block until a writer came
    with pytest.raises(SpecError, match=r"\[road\]\.knots_file: road knots file '.*road.fifo' "
                                        r"is a FIFO, not a regular file"):
        parse_campaign(spec(road='[road]\nknots_file = "road.fifo"'), str(tmp_path / "c.toml"))
    big = tmp_path / "big.csv"
    line = "12.5,0.0\n"
    rows = MAX_KNOTS_FILE_BYTES // len(line) + 1
    big.write_text("s_m,kappa_per_m\n" + "".join(f"{k * 0.5},0\n" for k in range(rows)))
    assert big.stat().st_size > MAX_KNOTS_FILE_BYTES
    with pytest.raises(SpecError, match=r"\[road\]\.knots_file: road knots file '.*big.csv' is "
                                        r"larger than 1048576 bytes \(1 MiB\)"):
        parse_campaign(spec(road='[road]\nknots_file = "big.csv"'), str(tmp_path / "c.toml"))
    far = tmp_path / "far.csv"
    far.write_text("s_m,kappa_per_m\n0,0\n900,0\n3e5,0\n")
    with pytest.raises(SpecError, match=r"\[road\]\.knots_file: line 4\.s_m: .* 300000 m long, "
                                        r"more than the longest road allowed, 200000 m"):
        parse_campaign(spec(road='[road]\nknots_file = "far.csv"'), str(tmp_path / "c.toml"))


@pytest.mark.parametrize("road, words", [
    ('[road]\nknots_file = "/dev/zero"', "'/dev/zero' is a device, not a regular file"),
    (_straight(1e12), "segments[0].length_m: the road would be 1e+12 m long"),
])
def test_simulate_refuses_the_same_roads_in_one_line(road, words, tmp_path):
    path = tmp_path / "r.toml"
    path.write_text(road + "\n")
    out = runner.invoke(app, ["simulate", "--scenario", "s2", "--controller", "esc",
                              "--road", str(path)])
    assert out.exit_code == 2, out.output
    line = out.stderr.strip()
    assert "\n" not in line and line.startswith(f"Error: --road {path}: [road].") and words in line


def test_simulate_refuses_a_speed_whose_run_would_outlast_the_time_bound():
    """The spec check's bound on the derived time limit, max(60 s, 4 distance / speed) <= 3600
    s, holds for simulate too: at 0.5 m/s an 800 m run would last 6400 s."""
    out = runner.invoke(app, ["simulate", "--scenario", "s2", "--speed", "0.5"])
    assert out.exit_code == 2, out.output
    line = out.stderr.strip()
    assert line == ("Error: --speed is too slow for a run of 800 m: it would last up to max(60 s, "
                    "4 x 800 m / speed) = 6400 s, more than a run may (3600 s of simulated "
                    "time); give at least 0.889 m/s, got 0.5")


def test_the_longest_road_is_a_road_and_one_step_longer_is_none():
    """The bound is the centreline table's: a road of MAX_ROAD_LENGTH_M builds (a node every
    TABLE_STEP_M), every builder refuses a longer one, naming its key."""
    road = Road(knots_s=(0.0, MAX_ROAD_LENGTH_M), knots_kappa=(0.0, 0.0))
    assert road.length_m == MAX_ROAD_LENGTH_M
    assert MAX_ROAD_LENGTH_M / TABLE_STEP_M * 5 * 8 < 2**25  # its table: 5 float64 columns
    longer = math.nextafter(MAX_ROAD_LENGTH_M, math.inf)
    with pytest.raises(RoadError) as err:
        Road(knots_s=(0.0, longer), knots_kappa=(0.0, 0.0))
    assert err.value.key == "knots_s"
    with pytest.raises(RoadError) as err:
        road_from_knots([(0.0, 0.0), (longer, 0.0)])
    assert err.value.key == "knots[1].s_m"


@settings(max_examples=60, deadline=None, derandomize=True,
          suppress_health_check=list(HealthCheck))
@given(low=st.floats(0.0, MAX_LATENCY_S), high=st.floats(0.0, MAX_LATENCY_S),
       jitter=st.one_of(st.none(), st.floats(0.0, 0.01)))
@example(low=0.9994, high=0.99999, jitter=None)  # a latency that rounds to 1 s
@example(low=0.0, high=0.9986, jitter=0.0012)  # rounds to 0.999 s, and its jitter past 1 s
def test_a_latency_the_check_accepts_is_a_loop_at_every_draw(low, high, jitter):
    """Whatever the check lets through, each end of the latency's support, rounded to the plant
    step as the runs round it, with the jitter's largest delay, is a LoopConfig."""
    low, high = min(low, high), max(low, high)
    loop = f"[loop]\nlatency_s = {{ uniform = [{low!r}, {high!r}] }}"
    if jitter is not None:
        loop += f"\njitter_s = {{ uniform = [0, {jitter!r}] }}"
    try:
        campaign = parse_campaign(spec(loop=loop))
    except SpecError as err:
        assert "[loop]." in str(err)
        return
    for end in (low, high):
        try:
            cfg = loop_config(campaign, {"latency_s": end}, seed=0)
        except LoopError as err:
            pytest.fail(f"latency {end!r} (rounded {round_latency(end)!r}) passed the check but "
                        f"is no loop: {err}")
        assert cfg.max_delay_s < MAX_LATENCY_S and isinstance(cfg, LoopConfig)
    assert len(list(iter_runs(campaign))) == 3  # and every set's draw expands


def test_a_knots_file_of_the_largest_size_still_reads(tmp_path):
    """The limit is on bytes: a regular file of exactly MAX_KNOTS_FILE_BYTES reads; one of a
    field the csv module refuses is one line, not a traceback."""
    path = tmp_path / "ok.csv"
    body = "s_m,kappa_per_m\n0,0\n900,0\n"
    blank = " " * 99 + "\n"  # blank lines, skipped
    pad = MAX_KNOTS_FILE_BYTES - len(body)
    path.write_text(body + blank * (pad // len(blank)) + "\n" * (pad % len(blank)))
    assert path.stat().st_size == MAX_KNOTS_FILE_BYTES
    campaign = parse_campaign(spec(road='[road]\nknots_file = "ok.csv"'),
                              str(tmp_path / "c.toml"))
    assert campaign.road.length_m == 900.0
    path.write_text(body + " " * 200_000 + "\n")
    with pytest.raises(SpecError, match=r"\[road\]\.knots_file: road knots file '.*ok.csv' does "
                                        r"not read as CSV: field larger than field limit"):
        parse_campaign(spec(road='[road]\nknots_file = "ok.csv"'), str(tmp_path / "c.toml"))


def test_a_launch_that_fails_on_a_new_folder_leaves_no_folder_behind(tmp_path, monkeypatch):
    """Not the campaign's folder, nor the --results folder it made on the way."""
    from drifteval.campaign import launch as launch_module
    from drifteval.campaign.store import CampaignStore, StoreError

    def full_disk(self, **kwargs):
        raise StoreError("cannot write: No space left on device")

    monkeypatch.setattr(CampaignStore, "compact", full_disk)
    results = tmp_path / "new" / "results"
    with pytest.raises(StoreError):
        launch_module.launch(parse_campaign(spec()), results, jobs=1, max_runs=1)
    assert not (tmp_path / "new").exists()
