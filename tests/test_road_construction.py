"""Roads as data (drifteval.scenario.road): presets, segments (straight, arc, clothoid), knots
and knot files build the same road where they describe the same curvature; a road's hash is its
content; bad input is a RoadError naming the segment, knot, file line or field it is about."""

import numpy as np
import pytest

from drifteval.scenario import road as road_mod
from drifteval.scenario.road import (
    MIN_RADIUS_M,
    Road,
    RoadError,
    min_turn_radius_m,
    paper_road,
    read_knots_csv,
    road_columns,
    road_from_knots,
    road_from_segments,
    road_preset,
)
from drifteval.scenario.scenarios import ScenarioError, make_scenario
from drifteval.vehicle.params import LC500


def _paper_segments():
    """The paper's road, read off its knots (kappa in units of 1/198 m), as segments."""
    segments = []
    knots = road_mod.PAPER_KNOTS
    for (s0, k0), (s1, k1) in zip(knots[:-1], knots[1:]):
        length = s1 - s0
        if k0 == k1 == 0.0:
            segments.append({"kind": "straight", "length_m": length})
        elif k0 == k1:
            segments.append({"kind": "arc", "length_m": length})
        elif k1 == 0.0:
            segments.append({"kind": "clothoid", "length_m": length, "to_straight": True})
        else:
            segments.append({"kind": "clothoid", "length_m": length, "to_radius_m": MIN_RADIUS_M,
                             "turn": "left" if k1 > 0.0 else "right"})
    return segments


def test_paper_road_given_as_segments_is_the_paper_road():
    segments = _paper_segments()
    assert segments[:3] == [
        {"kind": "straight", "length_m": 60.0},
        {"kind": "clothoid", "length_m": 65.0, "to_radius_m": 198.0, "turn": "right"},
        {"kind": "arc", "length_m": 60.0},
    ]
    built, paper = road_from_segments(segments), paper_road()
    assert built.name == "paper" and built == paper
    np.testing.assert_allclose(built.knots_s, paper.knots_s, rtol=0, atol=1e-12)
    np.testing.assert_allclose(built.knots_kappa, paper.knots_kappa, rtol=0, atol=1e-15)
    s = np.linspace(-10.0, 1010.0, 2041)
    np.testing.assert_allclose(built.heading(s), paper.heading(s), rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.column_stack(built.xy(s)), np.column_stack(paper.xy(s)),
                               rtol=0, atol=1e-9)


def _keyed(err, key):
    text = str(err.value)
    return err.value.key == key and key in text and "\n" not in text


SEG_STRAIGHT = {"kind": "straight", "length_m": 50.0}
SEG_TO_R = {"kind": "clothoid", "length_m": 40.0, "to_radius_m": 200.0, "turn": "left"}
SEG_ARC = {"kind": "arc", "length_m": 40.0}


@pytest.mark.parametrize(
    "segments, key, words",
    [
        ([{"kind": "straight", "length_m": 0.0}], "segments[0].length_m", "> 0 m, got 0"),
        ([SEG_STRAIGHT, {"kind": "arc", "length_m": -5.0, "radius_m": 100.0, "turn": "left"}],
         "segments[1].length_m", "> 0 m, got -5"),
        ([{"kind": "arc", "length_m": 10.0, "radius_m": 20.0, "turn": "left"}],
         "segments[0].radius_m", "below the road minimum 30 m"),
        ([SEG_STRAIGHT, {"kind": "clothoid", "length_m": 10.0, "to_curvature_per_m": -0.05}],
         "segments[1].to_curvature_per_m", "radius 20 m"),
        ([SEG_STRAIGHT, SEG_TO_R, SEG_ARC, SEG_STRAIGHT], "segments[3].kind",
         "would make the curvature jump"),
        ([SEG_STRAIGHT, SEG_TO_R, {"kind": "arc", "length_m": 40.0, "radius_m": 150.0,
                                   "turn": "left"}], "segments[2].radius_m", "curvature jump"),
        ([SEG_STRAIGHT, SEG_ARC], "segments[1].radius_m", "needs radius_m and turn"),
        ([SEG_STRAIGHT, {"kind": "clothoid", "length_m": 40.0}], "segments[1].to_radius_m",
         "exactly one of"),
        ([SEG_STRAIGHT, {"kind": "clothoid", "length_m": 40.0, "to_radius_m": 200.0}],
         "segments[1].turn", "needs turn"),
        ([{"kind": "bend", "length_m": 40.0}], "segments[0].kind", "one of straight"),
        ([{"kind": "straight", "length": 40.0}], "segments[0].length", "not a key"),
        ([{"kind": "straight", "length_m": "40"}], "segments[0].length_m", "must be a number"),
    ],
)
def test_bad_segments_name_the_entry(segments, key, words):
    with pytest.raises(RoadError) as err:
        road_from_segments(segments)
    assert _keyed(err, key) and words in str(err.value), str(err.value)


def test_radius_below_the_cars_turning_circle_is_refused():
    car = LC500.replace(delta_max=0.05)  # a car that cannot steer: L / tan(0.05) = 57 m
    assert min_turn_radius_m(car) == pytest.approx(car.L / np.tan(0.05))
    with pytest.raises(RoadError) as err:
        road_from_segments([{"kind": "arc", "length_m": 10.0, "radius_m": 40.0, "turn": "right"}],
                           vehicle=car)
    assert _keyed(err, "segments[0].radius_m") and "turning radius 57.29 m" in str(err.value)
    road = road_from_segments([{"kind": "arc", "length_m": 1000.0, "radius_m": 40.0,
                                "turn": "right"}])
    with pytest.raises(ScenarioError) as serr:  # the scenario checks its own car
        make_scenario("s2", 10.0, patches=(), road=road, vehicle=car)
    assert serr.value.field == "road" and "turning radius" in str(serr.value)


@pytest.mark.parametrize(
    "kwargs, key, words",
    [
        ({"lane_width_m": 2.0}, "lane_width_m", "in [2.5, 5] m, got 2.0"),
        ({"lane_width_m": 5.5}, "lane_width_m", "in [2.5, 5] m, got 5.5"),
        ({"n_lanes_each_way": 0}, "n_lanes_each_way", ">= 1"),
        ({"n_lanes_each_way": 1.5}, "n_lanes_each_way", "whole number"),
        ({"name": "paper"}, "name", "names the paper's road"),
        ({"name": "two words"}, "name", "letters, digits"),
    ],
)
def test_bad_layout_names_the_field(kwargs, key, words):
    for build in (lambda **kw: road_from_knots([(0.0, 0.0), (100.0, 0.0)], **kw),
                  lambda **kw: road_from_segments([SEG_STRAIGHT], **kw)):
        with pytest.raises(RoadError) as err:
            build(**kwargs)
        assert _keyed(err, key) and words in str(err.value), str(err.value)


@pytest.mark.parametrize(
    "knots, key, words",
    [
        ([(0.0, 0.0)], "knots", "at least 2 knots"),
        ([(0.0, 0.0), ("a", 0.0)], "knots[1].s_m", "must be a number"),
        ([(0.0, 0.0), (10.0, float("nan"))], "knots[1].kappa_per_m", "must be finite"),
        ([(0.0, 0.0), (10.0, 0.0), (5.0, 0.0)], "knots[2].s_m", "increase strictly: 5 m after 10"),
        ([(0.0, 0.0), (10.0, 0.0), (10.0, 0.0)], "knots[2].s_m", "increase strictly"),
        ([(5.0, 0.0), (10.0, 0.0)], "knots[0].s_m", "at s = 0 m"),
        ([(0.0, 0.0), (10.0, 0.1)], "knots[1].kappa_per_m", "below the road minimum"),
    ],
)
def test_bad_knots_name_the_knot(knots, key, words):
    with pytest.raises(RoadError) as err:
        road_from_knots(knots)
    assert _keyed(err, key) and words in str(err.value), str(err.value)


@pytest.mark.parametrize(
    "text, key, words",
    [
        ("s_m,kappa_per_m\n0,0\nten,0\n", "line 3.s_m", "'ten' is not a number"),
        ("s_m,kappa_per_m\n0,0\n10,inf\n", "line 3.kappa_per_m", "must be finite"),
        ("s_m,kappa_per_m\n0,0\n10,0\n8,0\n", "line 4.s_m", "8 m after 10 m"),
        ("s_m,kappa_per_m\n0,0\n10,0\n10,0.001\n", "line 4.s_m", "increase strictly"),
        ("s_m,kappa_per_m\n0,0\n", "knots", "has 1 knot(s)"),
        ("s_m,curvature\n0,0\n10,0\n", "header", "needs the columns s_m,kappa_per_m"),
    ],
)
def test_bad_knot_files_name_the_line(tmp_path, text, key, words):
    path = tmp_path / "road.csv"
    path.write_text(text)
    with pytest.raises(RoadError) as err:
        read_knots_csv(path)
    assert _keyed(err, key) and words in str(err.value), str(err.value)


def test_knot_file_round_trip_and_missing_file(tmp_path):
    path = tmp_path / "road.csv"
    road = road_preset("mountain")
    rows = "\n".join(f"{s!r},{k!r}" for s, k in zip(road.knots_s, road.knots_kappa))
    path.write_text("s_m,kappa_per_m\n" + rows + "\n\n")
    again = road_from_knots(read_knots_csv(path), lane_width_m=road.lane_width_m, name="mountain")
    assert again == road and again.hash() == road.hash()
    assert road_from_knots(read_knots_csv(path)).name == "custom"
    with pytest.raises(RoadError) as err:
        read_knots_csv(tmp_path / "nowhere.csv")
    assert _keyed(err, "path") and "no road knots file" in str(err.value)


def test_road_hash_and_name():
    paper, mountain = road_preset("paper"), road_preset("mountain")
    assert len(paper.hash()) == 12 and paper.hash() != mountain.hash()
    assert paper.hash() == Road(knots_s=paper.knots_s, knots_kappa=paper.knots_kappa).hash()
    renamed = Road(**{**mountain.to_dict(), "name": "pass"})
    assert renamed.hash() == mountain.hash() and renamed != mountain  # the hash is the content
    assert road_columns(mountain) == {"road_name": "mountain", "road_hash": mountain.hash()}
    assert paper_road().replace(lane_width_m=3.0).name == "custom"
    with pytest.raises(RoadError) as err:
        road_preset("alps")
    assert _keyed(err, "preset") and "paper, mountain" in str(err.value)
