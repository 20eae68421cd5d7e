"""The expansion's random draws and run ids are the same bits as numpy's Generators give them:
the uniform draws of a block of sets are computed without a Generator
(:func:`drifteval.campaign.seeding.first_randoms`), and the ids, the rows' drawn values and the
dry run's lines of the shipped specs and of specs with [vehicle], base_mu, normal and S3
distributions are the golden digests below, taken with an expansion that drew every value from
its own Generator. JAX is configured before use however it is first imported."""

import json
import subprocess
import sys
import zlib
from pathlib import Path

import numpy as np
import pytest

from drifteval.campaign import expand as expand_module
from drifteval.campaign.expand import (base_mu_of_set, ice_set, iter_run_groups, iter_runs,
                                       iter_set_draws, other_set, vehicle_set)
from drifteval.campaign.seeding import first_randoms
from drifteval.campaign.spec import Normal, Uniform, load_campaign, parse_campaign
from tests.helpers import digests

REPO = Path(__file__).resolve().parent.parent

SPECS = {
"vehicle-dists": """
[campaign]
name = "vd"
seed = 99
[scenario]
kind = "s2"
distance_m = 800
base_mu = { uniform = [0.3, 0.5] }
[ice]
sets = 40
mu = { uniform = [0.08, 0.15] }
patches = [
  { axle = "front", start_m = { uniform = [140, 160] }, length_m = { uniform = [5, 15] } },
  { axle = "rear", start_m = 415, length_m = { normal = [10, 2], clip = [5, 15] } },
]
[vehicle]
C_r = { uniform = [90e3, 130e3] }
h_cg = { normal = [0.48, 0.03], clip = [0.4, 0.56] }
m = [1900, 2100]
[grid]
controller = ["mpc", "esc"]
v_ref_mps = [15, 25]
""",
"normal-mu-big-seed": """
[campaign]
name = "nm"
seed = 9223372036854775807
[scenario]
kind = "s2"
distance_m = 800
base_mu = { normal = [0.4, 0.05], clip = [0.3, 0.5] }
[ice]
sets = 30
patches = [
  { axle = "both", start_m = { uniform = [100, 600] }, length_m = { uniform = [5, 30] }, mu = { uniform = [0.05, 0.2] } },
]
[vehicle]
C_f = { uniform = [70e3, 100e3] }
[grid]
controller = ["esc"]
v_ref_mps = [20]
""",
"seed-2-words": """
[campaign]
name = "s2w"
seed = 4294967296
[scenario]
kind = "s2"
distance_m = 800
[ice]
sets = 30
patches = [
  { axle = "front", start_m = 147, length_m = { uniform = [5, 15] } },
  { axle = "rear", start_m = 415, length_m = { uniform = [5, 15] } },
]
[grid]
controller = ["mpc", "esc"]
v_ref_mps = [15, 25]
""",
"seed-zero": """
[campaign]
name = "s0"
seed = 0
[scenario]
kind = "s2"
distance_m = 800
base_mu = { uniform = [0.3, 0.5] }
[ice]
sets = 12
patches = [
  { axle = "front", start_m = 147, length_m = { uniform = [5, 15] } },
]
[grid]
controller = ["esc"]
v_ref_mps = [25]
""",
"s3-dists": """
[campaign]
name = "s3d"
seed = 5
[scenario]
kind = "s3"
[other]
ice_s_m = [480, 500]
reaction_delay_s = { uniform = [0.2, 0.3] }
[grid]
controller = ["mpc", "esc"]
v_ref_mps = [25]
""",
}

# name: (runs, sha256 of the run ids in run order, sha256 of the dry run's lines), taken with the
# expansion that drew every value from its own Generator
GOLDEN = {
    "drift-vs-nodrift": (90, "14d7ad679ca935e51cfd6eb1", "f67cef671cd9a65d8637ad8c"),
    "paper-table1-lc500-paper": (600, "753965d16b9703accaf50111", "e805bbe16ace71187020ea76"),
    "paper-table1": (600, "a983b7d7b6aef08615e45cd3", "d8ec658963eb0f1a7686634a"),
    "s2-lc500-paper": (2, "2a6be9aa66595fb8eb8c64a1", "62e5d55f1bf576392d59baea"),
    "s3-oncoming": (54, "34d89d613d467f21dfde8f48", "c7923f6ae5b57e5281675d95"),
    # sensitivity-s2 with its 27 parameters (the real loop's six added), real-loop and the docs'
    # spec with its [loop] section: taken when [loop] was added (the docs' spec without [loop]
    # gave the same 240 runs as before it)
    "sensitivity-s2": (448, "dfd5e79f3c6385c3491372ca", "d3d274821a8b1de09d8039f0"),
    "real-loop": (2400, "38e717319388436b8ccf4529", "38bae10e126c67512233bd5e"),
    "smoke": (16, "460016357620eaf93da96180", "a81aacc3dfd3f4ee2ba729e4"),
    # the docs' spec with its [road] and its lateral patches (split-mu): from the commit that
    # added them; without them it gives the digests before (test below)
    "docs": (720, "f9e20d66cfa1b2897af1b689", "670774da6c2a109e969e0e6e"),
    "split-mu": (180, "534c9ce7885af3196341785f", "640a967f8a2e9c1617a573af"),
    # the docs' spec with its [belief] (without it: "docs" above) and the model-error studies:
    # from the commit that added beliefs
    "docs-belief": (1440, "9050afe18903d3cd8e720f16", "61f2493cc885dfe8408cecfe"),
    "model-error": (1680, "bc3745b303282509f755c5dd", "5ac647f49b5bf0ffb2278096"),
    "model-error-screening": (220, "cd9e9efbcbe97722a29bcd73", "2fbcef3faaf231b67a7f1046"),
    "slow-steering": (120, "8c08e86c9a0153e0094cea93", "4f17f936c25d0f99cb083007"),
    "vehicle-dists": (320, "d3100f1e0fa2d0edb08a9787", "c1a25c424573136119b4c094"),
    "normal-mu-big-seed": (30, "69db24ca61ee0f3ce3215d57", "9c757ffc6a68a4b7c76bd7ed"),
    "seed-2-words": (120, "f6c9a88d31f14962d9913d83", "08b2416e5e586d9471378a1c"),
    "seed-zero": (12, "07c844789ff7455698345451", "9ca45a2fd9a3625a5575e93b"),
    "s3-dists": (4, "e9d78f168dce49c9c167c3ab", "ae5758cb3fafb584dd36acec"),
}


def campaigns() -> dict:
    # a search's or an estimate's runs are decided by its stages (tests/test_adaptive.py)
    out = {p.stem: load_campaign(p) for p in sorted((REPO / "campaigns").glob("*.toml"))
           if not {"[calibration]", "[search]", "[estimate]"} & set(p.read_text().split())}
    doc = (REPO / "docs" / "interfaces.md").read_text().split("```toml\n")[1].split("```")[0]
    out["docs-belief"] = parse_campaign(doc)
    # without its [belief] section the docs' spec keeps the runs it had before beliefs existed
    belief = doc[doc.index("[belief]"):doc.index("[loop]")]
    out["docs"] = parse_campaign(doc.replace(belief, ""))
    out.update({name: parse_campaign(text, name) for name, text in SPECS.items()})
    return out


CAMPAIGNS = campaigns()


def test_every_shipped_spec_has_a_golden_digest():
    assert set(CAMPAIGNS) == set(GOLDEN)


@pytest.mark.parametrize("name", sorted(GOLDEN))
def test_run_ids_and_dry_run_lines_are_unchanged(name):
    assert digests(CAMPAIGNS[name]) == GOLDEN[name]


def test_the_docs_spec_without_road_and_sides_keeps_its_earlier_runs():
    """Roads and lateral extents change no run of a spec that does not use them."""
    text = CAMPAIGNS["docs"].text
    text = text[:text.index("[road]")] + text[text.index("[ice]"):]
    text = "\n".join(line for line in text.split("\n")
                     if "side =" not in line and "e_m = [" not in line)
    assert digests(parse_campaign(text)) == (720, "c68917b27ddeb45f53ed4ddf",
                                             "9302b78d624a0c5a4ab41263")


@pytest.mark.parametrize("name", ["vehicle-dists", "normal-mu-big-seed", "s3-dists", "docs"])
def test_the_generator_path_gives_the_same_runs(name, monkeypatch):
    """With the fast draws off (what a platform whose bits differ gets), the same runs."""
    monkeypatch.setattr(expand_module, "_fast_draws_hold", lambda: False)
    assert digests(CAMPAIGNS[name]) == GOLDEN[name]


KEYS = [((7,), (1, 1)), ((0,), (0, 0)), ((2**63 - 1,), (2, 1)), ((2**32,), (300,)),
        ((2**32 - 1,), (200, zlib.crc32(b"C_r"))), ((2025,), (100,)),
        ((5, 6), (7, 8, 9))]


@pytest.mark.parametrize("prefix,suffix", KEYS)
def test_first_randoms_are_the_first_draw_of_numpys_generator(prefix, suffix):
    sets = range(0, 600)
    got = first_randoms(prefix, sets, suffix)
    want = [np.random.default_rng([*prefix, i, *suffix]).random() for i in sets]
    assert got == want  # bit for bit
    far = range(2**32 - 3, 2**32)
    assert first_randoms(prefix, far, suffix) == [
        np.random.default_rng([*prefix, i, *suffix]).random() for i in far]
    for low, high in ((5.0, 15.0), (0.1, 0.1), (-3.5, 1e5), (90e3, 130e3)):
        dist = Uniform(low, high)
        assert [low + (high - low) * u for u in got[:200]] == [
            dist.sample(np.random.default_rng([*prefix, i, *suffix])) for i in sets[:200]]


def test_first_randoms_refuses_what_it_cannot_compute():
    with pytest.raises(ValueError):
        first_randoms((7,), range(2**32, 2**32 + 2), (1,))
    assert first_randoms((7,), range(3, 3), (1,)) == []


@pytest.mark.parametrize("name", ["vehicle-dists", "normal-mu-big-seed", "seed-2-words",
                                  "seed-zero", "s3-dists", "paper-table1", "docs"])
def test_set_draws_equal_the_one_set_functions(name):
    """Block by block (7 sets, so blocks end mid-campaign) the draws are those of ice_set,
    other_set, vehicle_set and base_mu_of_set, which draw from numpy's Generators."""
    campaign = CAMPAIGNS[name]
    draws = list(iter_set_draws(campaign, block=7))
    assert len(draws) == campaign.sets
    for i, d in enumerate(draws):
        assert d.patches == expand_module._patch_dicts(campaign, i)
        assert [expand_module.IcePatch(**p) for p in d.patches] == list(ice_set(campaign, i))
        assert d.other == other_set(campaign, i)
        assert d.vehicle == vehicle_set(campaign, i)
        assert d.base_mu == base_mu_of_set(campaign, i)
    tail = range(campaign.sets // 2, campaign.sets)
    assert list(iter_set_draws(campaign, tail, block=3)) == draws[tail.start:]


def test_specs_with_normal_distributions_still_draw_them():
    campaign = CAMPAIGNS["vehicle-dists"]
    assert isinstance(dict(campaign.vehicle)["h_cg"], Normal)
    values = {d.vehicle["h_cg"] for d in iter_set_draws(campaign)}
    assert len(values) == campaign.sets and all(0.4 <= v <= 0.56 for v in values)


def test_groups_hold_the_runs_of_a_set_and_the_scenarios_draws():
    campaign = CAMPAIGNS["vehicle-dists"]
    groups = list(iter_run_groups(campaign))
    assert len(groups) == campaign.sets * len(campaign.vehicle_grid)
    assert [r for g in groups for r in g.runs] == list(iter_runs(campaign))
    for g in groups[:10]:
        for r in g.runs:
            scenario = json.loads(r.scenario_json)
            assert r.ice_set == g.ice_set and scenario["friction"]["base_mu"] == g.base_mu
            assert scenario["friction"]["patches"] == list(g.patches)
            assert scenario["vehicle"] == g.car


# -- JAX is configured however it is first imported ----------------------------------------------


def python(code: str) -> str:
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, cwd=REPO)
    return out.stdout.strip()


CHECK = ("import jax, jax.numpy as jnp; from drifteval._jax import cache_dir; "
         "print(jax.config.jax_enable_x64, jax.config.jax_platforms, jnp.asarray(1.0).dtype, "
         "jax.config.jax_compilation_cache_dir == str(cache_dir()), "
         "jax.config.jax_persistent_cache_min_entry_size_bytes)")


@pytest.mark.parametrize("first", [
    "from drifteval.vehicle.params import LC500; from drifteval.vehicle import single_track; "
    "single_track.steady_state(LC500, 20.0)",  # the first use of a model
    "import drifteval.sim.plant",  # a module that jits at import
    "import jax; from drifteval.sim import closed_loop",  # JAX before drifteval
    "import drifteval; drifteval.configure_jax(); import jax._src.config",  # a user's own JAX
])
def test_jax_is_configured_before_it_can_trace(first):
    """However JAX comes in (at drifteval's first use of it, through a module that jits at
    import, before drifteval, or for a user's own JAX code), it is float64 on the CPU with the
    persistent cache before anything is traced."""
    assert python(f"{first}; {CHECK}") == "True cpu float64 True -1"


@pytest.mark.parametrize("name", ["paper-table1", "s3-oncoming", "sensitivity-s2", "docs",
                                  "vehicle-dists"])
def test_run_keys_are_the_runs_ids_and_grid_points(name):
    from drifteval.campaign.aggregate import expected_runs
    from drifteval.campaign.expand import iter_run_keys

    campaign = CAMPAIGNS[name]
    want = [(r.run_id, r.arm_name, r.controller, r.v_ref_mps, r.ice_set, r.grid_point)
            for r in iter_runs(campaign)]
    assert [tuple(k) for k in iter_run_keys(campaign)] == want
    table = expected_runs(campaign)  # from the keys
    assert list(zip(*(table[c].to_pylist() for c in table.column_names))) == want
