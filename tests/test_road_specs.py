"""Roads, split-mu ice and traffic as campaign data: the spec's [road] (a preset, knots inline or
from a file, segments), a patch's side and band, [other] in any scenario and the ego's lane;
their run ids, rows and bad input; a split-mu campaign end to end; and the ``road`` command.
The roads themselves are tests/test_road_construction.py's."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from drifteval.campaign.expand import expand, run_id_of
from drifteval.campaign.runner import config_columns
from drifteval.campaign.spec import SpecError, parse_campaign
from drifteval.campaign.store import CampaignStore
from drifteval.cli import app
from drifteval.scenario.scenarios import Scenario

runner = CliRunner()

BASE = """
[campaign]
name = "r"
seed = 9
[scenario]
kind = "s2"
distance_m = 300
{road}
[ice]
sets = 3
patches = [ {{ axle = "both", start_m = {{ uniform = [100, 150] }}, length_m = 20{extra} }} ]
[grid]
controller = ["esc"]
v_ref_mps = [20]
{other}
"""


def spec(road="", extra="", other="") -> str:
    return BASE.format(road=road, extra=extra, other=other)


def _ids(text):
    return [r.run_id for r in expand(parse_campaign(text))]


def _consistent(run):
    """A run's scenario JSON is what its Scenario writes, and its id hashes that JSON."""
    scenario = json.loads(run.scenario_json)
    assert Scenario.from_dict(scenario).to_dict() == scenario
    assert run.run_id == run_id_of(run.config())


def test_the_paper_preset_is_the_default_road_and_keeps_every_run_id():
    assert _ids(spec(road='[road]\npreset = "paper"')) == _ids(spec())
    assert parse_campaign(spec()).to_dict().get("road") is None  # old specs hash as before


def test_a_road_changes_the_run_ids_and_the_rows_say_which_road():
    plain = expand(parse_campaign(spec()))
    mountain = expand(parse_campaign(spec(road='[road]\npreset = "mountain"')))
    narrow = expand(parse_campaign(spec(road="[road]\nlane_width_m = 3.0")))
    assert len({r.run_id for r in plain + mountain + narrow}) == 9
    for run in mountain + narrow:
        _consistent(run)
    row = config_columns(mountain[0])
    assert row["road_name"] == "mountain" and len(row["road_hash"]) == 12
    assert "road_name" not in config_columns(plain[0])  # the paper's rows have no road columns
    assert mountain[0].scenario.road.lane_width_m == pytest.approx(3.3528)
    assert mountain[0].scenario.e_ref_m == pytest.approx(-3.3528 / 2)
    assert narrow[0].scenario.road.left_edge_m == 3.0


def test_a_road_of_knots_inline_or_from_a_file_is_the_same_road(tmp_path):
    knots = [[0, 0], [150, 0], [210, 0.00667], [410, 0.00667], [470, 0], [900, 0]]
    inline = spec(road=f"[road]\nlane_width_m = 3.0\nknots = {knots}")
    (tmp_path / "road.csv").write_text("s_m,kappa_per_m\n" + "\n".join(f"{s},{k}" for s, k in knots))
    path = tmp_path / "c.toml"
    path.write_text(spec(road='[road]\nlane_width_m = 3.0\nknots_file = "road.csv"'))
    from drifteval.campaign.spec import load_campaign

    from_file = load_campaign(path)
    assert [r.run_id for r in expand(from_file)] == _ids(inline)
    assert from_file.to_dict()["road"]["knots_kappa"][2] == 0.00667  # the folder holds the knots


def test_lateral_extents_change_run_ids_only_when_given_and_draw_without_moving_other_draws():
    full = expand(parse_campaign(spec()))
    left = expand(parse_campaign(spec(extra=', side = "left"')))
    band = expand(parse_campaign(spec(extra=", e_m = [-1.5, { uniform = [-1.0, -0.5] }]")))
    choice = expand(parse_campaign(spec(extra=', side = { choice = ["left", "right"] }')))
    assert len({r.run_id for r in full + left + band}) == 9
    for a, c in zip(left, choice):  # a drawn side is that side's run
        assert (a.run_id == c.run_id) == (c.scenario.patches[0].side == "left")
    for runs in (left, band, choice):
        for a, b in zip(full, runs):  # the same starts: the lateral draws use keys of their own
            assert a.scenario.patches[0].start_m == b.scenario.patches[0].start_m
            _consistent(b)
    assert {r.scenario.patches[0].side for r in left} == {"left"}
    assert all(-1.0 <= r.scenario.patches[0].e_m[1] <= -0.5 for r in band)
    assert {r.scenario.patches[0].side for r in choice} <= {"left", "right"}
    row = config_columns(band[0])
    assert row["patch0_e_from_m"] == -1.5 and -1.0 <= row["patch0_e_to_m"] <= -0.5
    assert config_columns(left[0])["patch0_side"] == "left"
    assert "patch0_side" not in config_columns(full[0])


def test_an_oncoming_car_in_s2():
    runs = expand(parse_campaign(spec(other="[other]\nreaction_delay_s = 0.3")))
    assert runs[0].scenario.other is not None and runs[0].scenario.other.reaction_delay_s == 0.3
    assert config_columns(runs[0])["other_reaction_delay_s"] == 0.3
    _consistent(runs[0])


@pytest.mark.parametrize("road, extra, key, why", [
    ('[road]\nsegments = [{ kind = "straight", length_m = 0 }]', "",
     "[road].segments[0].length_m", "length must be > 0 m"),
    ("[road]\nlane_width_m = 6", "", "[road].lane_width_m", "in [2.5, 5] m"),
    ('[road]\nknots_file = "nowhere.csv"', "", "[road].knots_file", "no road knots file"),
    ('[road]\npreset = "alps"', "", "[road].preset", "presets: paper, mountain"),
    ("[road]\nknots = [[0, 0], [50, 0.5], [900, 0]]", "", "[road].knots[1].kappa_per_m",
     "radius"),
    ("", ", e_m = [0.5, -0.5]", "[ice].patches[0].e_m", "e_from < e_to"),
    ("", ", e_m = [-9, -1]", "[ice].patches[0].e_m", "beyond the road"),
    ("", ', side = "middle"', "[ice].patches[0].side", "one of full, left, right"),
    ("", ', side = "left", e_m = [-1, 0]', "[ice].patches[0]", "side or e_m, not both"),
    ("[road]\nknots = [[0, 0], [200, 0]]", "", "[scenario].distance_m", "road length"),
])
def test_bad_roads_and_bands_are_one_line_naming_the_key(road, extra, key, why):
    with pytest.raises(SpecError) as err:
        parse_campaign(spec(road=road, extra=extra))
    assert f"{key}:" in str(err.value) and why in str(err.value), str(err.value)


def test_a_split_mu_campaign_runs_and_its_folder_stands_alone(tmp_path, monkeypatch):
    """A mountain-road campaign with a left-track patch, its knots from a file that is then
    removed: the rows say which road and which side, the trace's left wheels meet the ice, and
    resume works from the manifest alone."""
    monkeypatch.setenv("DRIFTEVAL_COMPACT_MIN_FILES", "1000")
    from drifteval.scenario.road import mountain_road

    road = mountain_road()
    (tmp_path / "m.csv").write_text("s_m,kappa_per_m\n" + "\n".join(
        f"{s!r},{k!r}" for s, k in zip(road.knots_s, road.knots_kappa)))
    text = BASE.format(road='[road]\nlane_width_m = 3.3528\nknots_file = "m.csv"\nname = "mine"',
                       extra=', side = "left"', other="").replace("sets = 3", "sets = 1")
    path = tmp_path / "c.toml"
    path.write_text(text)
    res = tmp_path / "res"
    out = runner.invoke(app, ["run", str(path), "--results", str(res), "--jobs", "1"])
    assert out.exit_code == 0, out.output
    (tmp_path / "m.csv").unlink()
    row = CampaignStore(res / "r").read_rows().to_pylist()[0]
    assert row["road_name"] == "mine" and row["patch0_side"] == "left" and row["status"] == "ok"
    import pyarrow.parquet as pq

    t = pq.read_table(CampaignStore(res / "r").trace_path(row["run_id"])).to_pandas()
    on = (t.s_m > row["patch0_start_m"] + 5) & (t.s_m < row["patch0_start_m"] + 15)
    assert on.any() and (t.mu_fl[on] == 0.1).all() and (t.mu_fr[on] == 0.4).all()
    again = runner.invoke(app, ["resume", str(res / "r"), "--jobs", "1"])
    assert again.exit_code == 0 and "1 done, 0 to run" in again.output, again.output
    assert Path(res / "r" / "manifest.json").is_file()


def test_the_road_command_reads_presets_files_and_sided_patches(tmp_path):
    out = runner.invoke(app, ["road", "--road-preset", "mountain", "--ice", "both:300:40:0.1:left"])
    assert out.exit_code == 0, out.output
    assert out.stdout.startswith("road mountain (") and "R_min = 135 m" in out.stdout
    assert "ice (both axles, left track), mu = 0.1: s = 300-340 m" in out.stdout
    road = tmp_path / "r.toml"
    road.write_text('[road]\nlane_width_m = 3.0\nsegments = [{ kind = "straight", length_m = 900 }]\n')
    out = runner.invoke(app, ["road", "--road", str(road)])
    assert out.exit_code == 0 and "edges at e = -3 / 3 m" in out.stdout, out.output
    road.write_text("[road]\nlane_width_m = 7\n")
    for args, line in ((["--road", str(road)], f"Error: --road {road}: [road].lane_width_m: "
                                               "lane width must be in [2.5, 5] m, got 7"),
                       (["--road-preset", "alps"], "Error: --road-preset unknown road preset "
                                                   "'alps'; presets: paper, mountain"),
                       (["--ice", "both:1:2:0.1:up"], "Error: --ice bad ice patch "
                                                      "'both:1:2:0.1:up': side 'up' is not one "
                                                      "of full, left, right")):
        bad = runner.invoke(app, ["road", *args])
        assert bad.exit_code == 2 and bad.stderr.strip() == line, bad.output


def test_the_ego_lane_is_a_lane_of_the_road():
    two = spec().replace("distance_m = 300", "distance_m = 300\nego_lane = 2")
    run = expand(parse_campaign(two))[0]
    assert run.scenario.ego_lane == 2 and run.scenario.e_ref_m == pytest.approx(1.85)
    with pytest.raises(SpecError, match=r"\[scenario\]\.ego_lane: must be a whole number in "
                                         r"\[1, 2\]"):
        parse_campaign(two.replace("ego_lane = 2", "ego_lane = 3"))
