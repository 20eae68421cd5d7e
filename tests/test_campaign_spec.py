"""Campaign specs and their expansion: a bad spec is one line naming file, key and what is
allowed, exit 2, nothing written; ice set i is the same friction environment for every controller
and speed and whatever the number of sets; run ids are stable across processes."""

import json
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from drifteval.campaign.expand import expand, ice_set
from drifteval.campaign.spec import SpecError, load_campaign, parse_campaign
from drifteval.cli import app

runner = CliRunner()
REPO = Path(__file__).resolve().parent.parent

GOOD = """
[campaign]
name = "t"
seed = 11

[scenario]
kind = "s2"
distance_m = 200

[ice]
sets = 5
mu = 0.1
patches = [
  { axle = "front", start_m = 50, length_m = { uniform = [5, 15] } },
  { axle = "rear", start_m = { uniform = [100, 120] }, length_m = { uniform = [5, 15] } },
  { axle = "both", start_m = 150, length_m = 10, mu = { uniform = [0.1, 0.2] } },
]

[grid]
controller = ["mpc", "esc"]
v_ref_mps = [15, 25]
"""


def with_patches(patches: str) -> str:
    """GOOD with its [ice].patches replaced by the TOML array ``patches``."""
    head, rest = GOOD.split("patches = [", 1)
    return head + f"patches = {patches}\n" + rest.split("]\n", 1)[1].split("\n", 1)[1]


def spec(text: str = GOOD, **replace: str) -> str:
    """GOOD with whole lines replaced: ``spec(sets="sets = 0")`` swaps the line starting 'sets'."""
    lines = text.splitlines()
    for key, new in replace.items():
        hits = [k for k, line in enumerate(lines) if line.split("=")[0].strip() == key]
        assert len(hits) == 1, key
        lines[hits[0]] = new
    return "\n".join(lines) + "\n"


def test_shipped_campaigns_parse():
    paper = load_campaign(REPO / "campaigns" / "paper-table1.toml")
    assert (paper.n_runs, paper.sets, paper.controllers, paper.v_ref_mps) == (
        600, 100, ("mpc", "esc"), (15.0, 20.0, 25.0))
    assert [p.axle for p in paper.patches] == ["front", "rear", "both"]
    assert [(p.length_m.low, p.length_m.high) for p in paper.patches] == [(5.0, 15.0)] * 3
    smoke = load_campaign(REPO / "campaigns" / "smoke.toml")
    assert smoke.n_runs == 16 and len(expand(smoke)) == 16
    # smoke is paper-table1 cut down: the same runs, the same ids
    paper_ids = {r.run_id for r in expand(paper)}
    assert {r.run_id for r in expand(smoke)} <= paper_ids


BAD = [
    ("syntax", spec(seed="seed = = 3"), "TOML syntax error"),
    ("unknown section", GOOD + "\n[extra]\nx = 1\n", "[extra]: unknown key; allowed in the file: "
                                                     "campaign, scenario, ice, grid, controller"),
    ("unknown key", spec(seed="seed = 11\nseeed = 3"), "[campaign].seeed: unknown key; allowed "
                                                       "in [campaign]: name, seed"),
    ("unknown patch key", with_patches('[ { axle = "rear", start_m = 9, length_m = 5, size = 3 } ]'),
     "[ice].patches[0].size: unknown key; allowed in [ice].patches[0]: axle, start_m, length_m"),
    ("wrong type", spec(sets='sets = "100"'), "[ice].sets: must be an integer in [1, "),
    ("wrong type of speeds", spec(v_ref_mps='v_ref_mps = "fast"'),
     "[grid].v_ref_mps: must be a non-empty list of speeds in m/s, got 'fast'"),
    ("negative speed", spec(v_ref_mps="v_ref_mps = [15, -3]"),
     "[grid].v_ref_mps[1]: must be in (0, 60] m/s, got -3"),
    ("speed as km/h", spec(v_ref_mps="v_ref_mps = [90]"),
     "[grid].v_ref_mps[0]: must be in (0, 60] m/s, got 90"),
    ("empty grid", spec(controller="controller = []"),
     "[grid].controller: must be a non-empty list of arm or controller names, got []"),
    ("unknown controller", spec(controller='controller = ["pid"]'),
     "[grid].controller: unknown controller 'pid'; available: esc, mpc"),
    ("missing key", spec(seed="#"), "[campaign].seed: is required"),
    ("patch beyond the road", with_patches('[ { axle = "rear", start_m = { uniform = [900, 995] }, '
                                           'length_m = 10 } ]'),
     "[ice].patches[0]: can end at s = 1005 m, beyond the road (s from 0 to 1000 m)"),
    ("patch before the road", with_patches('[ { axle = "rear", start_m = -5, length_m = 10 } ]'),
     "[ice].patches[0].start_m: must be >= 0 m"),
    ("bad axle", with_patches('[ { axle = "roof", start_m = 5, length_m = 10 } ]'),
     "[ice].patches[0].axle: must be one of front, rear, both, got 'roof'"),
    ("bad distribution", spec(mu="mu = { normal = [0.1, 0.01] }"),
     "[ice].mu: must be in (0, 1.5] over its whole support, got { normal = [0.1, 0.01] }"),
    ("reversed uniform", spec(mu="mu = { uniform = [0.2, 0.1] }"),
     "[ice].mu: uniform needs [low, high] with low <= high"),
    ("bad scenario kind", spec(kind='kind = "s9"'), "[scenario].kind: must be one of s1, s2"),
    ("negative distance", spec(distance_m="distance_m = -3"),
     "[scenario].distance_m: must be > 0 m, got -3"),
    ("run beyond the road", spec(distance_m="distance_m = 1200"),
     "[scenario].distance_m: s0_m + distance_m must be <= the road length 1000 m"),
    ("unknown controller option", GOOD + "\n[controller.esc]\nk_nothing = 1\n",
     "[controller.esc].k_nothing: unknown option of controller 'esc'; allowed: x_la_m, "),
    ("bad campaign name", spec(name='name = "../x"'), "[campaign].name: must be a folder name"),
]


@pytest.mark.parametrize("case, text, expected", BAD, ids=[c for c, _, _ in BAD])
def test_bad_spec_is_one_line_naming_file_and_key_exit_2_nothing_written(
    tmp_path, case, text, expected
):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    results = tmp_path / "results"
    result = runner.invoke(app, ["run", str(path), "--results", str(results)])
    assert result.exit_code == 2, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in result.output, result.output
    assert lines[0].startswith(f"Error: {path}: "), lines[0]
    assert expected in lines[0], lines[0]
    assert not results.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["bad.toml"]
    with pytest.raises(SpecError):
        parse_campaign(text, str(path))


def test_missing_spec_file(tmp_path):
    result = runner.invoke(app, ["run", str(tmp_path / "nope.toml")])
    assert result.exit_code == 2 and "nope.toml: no such file" in result.stderr


# -- expansion and seeding ------------------------------------------------------------------------


def test_ice_set_is_shared_by_every_controller_and_speed():
    campaign = parse_campaign(GOOD)
    runs = expand(campaign)
    assert len(runs) == 5 * 2 * 2 == len({r.run_id for r in runs})
    by_set: dict[int, set[str]] = {}
    for r in runs:
        by_set.setdefault(r.ice_set, set()).add(json.dumps(r.patches, sort_keys=True))
    assert all(len(variants) == 1 for variants in by_set.values())  # paired comparison
    assert len({next(iter(v)) for v in by_set.values()}) == 5  # and the sets differ


def test_ice_set_depends_on_seed_and_index_alone():
    five = parse_campaign(GOOD)
    ten = parse_campaign(spec(sets="sets = 10"))
    assert ice_set(five, 3) == ice_set(ten, 3)
    ids5 = {(r.ice_set, r.controller, r.v_ref_mps): r.run_id for r in expand(five)}
    ids10 = {(r.ice_set, r.controller, r.v_ref_mps): r.run_id for r in expand(ten)}
    assert all(ids10[key] == rid for key, rid in ids5.items())
    reseeded = parse_campaign(spec(seed="seed = 12"))
    assert ice_set(reseeded, 3) != ice_set(five, 3)


def test_drawn_patches_respect_their_distributions():
    campaign = parse_campaign(spec(sets="sets = 200"))
    sets = [ice_set(campaign, i) for i in range(campaign.sets)]
    front = [s[0] for s in sets]
    rear = [s[1] for s in sets]
    both = [s[2] for s in sets]
    assert all(p.start_m == 50.0 and 5.0 <= p.length_m <= 15.0 and p.mu == 0.1 for p in front)
    assert all(100.0 <= p.start_m <= 120.0 and p.axle == "rear" for p in rear)
    assert all(p.length_m == 10.0 and 0.1 <= p.mu <= 0.2 for p in both)
    lengths = sorted(p.length_m for p in front)
    assert lengths[0] < 6.0 and lengths[-1] > 14.0  # spans the interval


def test_run_id_is_a_hash_of_the_configuration():
    base = {(r.ice_set, r.controller, r.v_ref_mps): r.run_id for r in expand(parse_campaign(GOOD))}
    renamed = {(r.ice_set, r.controller, r.v_ref_mps): r.run_id
               for r in expand(parse_campaign(spec(name='name = "other"')))}
    assert renamed == base  # the campaign's name is not part of a run
    as_floats = {(r.ice_set, r.controller, r.v_ref_mps): r.run_id
                 for r in expand(parse_campaign(spec(v_ref_mps="v_ref_mps = [15.0, 25.0]")))}
    assert as_floats == base
    tuned = {(r.ice_set, r.controller, r.v_ref_mps): r.run_id
             for r in expand(parse_campaign(GOOD + "\n[controller.mpc]\nW_e = 2.0\n"))}
    assert all((tuned[k] == v) == (k[1] == "esc") for k, v in base.items())  # options hashed
    longer = {(r.ice_set, r.controller, r.v_ref_mps): r.run_id
              for r in expand(parse_campaign(spec(distance_m="distance_m = 250")))}
    assert not set(longer.values()) & set(base.values())


def test_run_ids_are_stable_across_processes(tmp_path):
    path = tmp_path / "t.toml"
    path.write_text(GOOD)
    code = ("import json, sys; from drifteval.campaign.spec import load_campaign; "
            "from drifteval.campaign.expand import expand; "
            "print(json.dumps([r.run_id for r in expand(load_campaign(sys.argv[1]))]))")
    out = subprocess.run([sys.executable, "-c", code, str(path)], capture_output=True, text=True,
                         check=True, env={"PYTHONHASHSEED": "123", "PATH": "/usr/bin:/bin"})
    assert json.loads(out.stdout) == [r.run_id for r in expand(load_campaign(path))]


def test_run_spec_round_trips_through_json():
    from drifteval.campaign.expand import RunSpec

    run = expand(parse_campaign(GOOD))[0]
    again = RunSpec.from_dict(json.loads(json.dumps(run.to_dict())))
    assert again == run and again.scenario == run.scenario


def test_dry_run_lists_every_run_and_writes_nothing(tmp_path):
    path = tmp_path / "t.toml"
    path.write_text(GOOD)
    result = runner.invoke(app, ["run", str(path), "--dry-run", "--results", str(tmp_path / "r")])
    assert result.exit_code == 0, result.output
    ids = {r.run_id for r in expand(parse_campaign(GOOD))}
    listed = {line.split()[0] for line in result.stdout.splitlines()[1:-1]}
    assert listed == ids and "20 runs (5 sets x 2 speeds x 2 arms)" in result.stdout
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize("name", ["paper-table1", "s3-oncoming", "smoke", "docs"])
def test_fast_expansion_equals_the_plain_path(name):
    """iter_runs assembles each scenario's JSON and each id's canonical JSON from pieces: they
    are what Scenario.to_dict and run_config's hash give, run by run."""
    from drifteval.campaign.expand import run_config, run_id_of
    from drifteval.scenario.scenarios import Scenario

    if name == "docs":  # [vehicle] grid and distributions, base_mu, arms, [controller.mpc]
        doc = (REPO / "docs" / "interfaces.md").read_text()
        campaign = parse_campaign(doc.split("```toml\n")[1].split("```")[0])
    else:
        campaign = load_campaign(REPO / "campaigns" / f"{name}.toml")
    for r in expand(campaign)[:: 7 if name in ("paper-table1", "docs") else 1]:
        scenario = json.loads(r.scenario_json)
        assert Scenario.from_dict(scenario).to_dict() == scenario
        assert r.scenario_json == json.dumps(scenario, sort_keys=True)
        config = run_config(scenario, r.controller, json.loads(r.controller_options_json),
                            r.ice_set, r.seed)
        assert run_id_of(config) == r.run_id


def test_a_folders_spec_is_read_back_without_building_its_controllers():
    """table and status read the spec of a folder without building its arms' controllers (they
    need none): a plugin removed since the launch does not hide the tables."""
    text = GOOD.replace('controller = ["mpc", "esc"]', 'controller = ["esc", "gone.plugin:make"]')
    with pytest.raises(SpecError, match="gone.plugin:make"):
        parse_campaign(text, "x.toml")
    campaign = parse_campaign(text, "x.toml", check_controllers=False)
    assert campaign.arm_names == ("esc", "gone.plugin:make") and campaign.n_runs == 20
