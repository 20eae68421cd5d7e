"""The pydantic layer of campaign specs: the translator turns a pydantic error's location into
the spec's key and its type into what is allowed, for every value form; a spec given as data is
the spec its TOML is."""

import copy
import math
import tomllib

import pytest
from pydantic import TypeAdapter, ValidationError

from drifteval.campaign.spec import models as spec_models
from drifteval.campaign.spec import (Choice, Constant, Normal, SpecError, Uniform,
                                     campaign_from_data, parse_campaign, to_toml)
from drifteval.campaign.spec.types import spec_key

BASE = """
[campaign]
name = "forms"
seed = 1

[scenario]
kind = "s2"
distance_m = 300

[ice]
sets = 2
patches = [ { axle = "rear", start_m = 100, length_m = 10 } ]

[grid]
controller = ["esc"]
v_ref_mps = [20]
"""


def data(**changes) -> dict:
    """BASE as tables, with ``changes`` given as ``"section.key" = value`` (``patch.<key>`` for
    the first patch)."""
    doc = tomllib.loads(BASE)
    for where, value in changes.items():
        section, key = where.split(".", 1)
        table = doc["ice"]["patches"][0] if section == "patch" else doc.setdefault(section, {})
        table[key] = value
    return doc


def error(doc: dict) -> tuple[str, str]:
    """The (key, message) the translator makes of the first pydantic error of ``doc``."""
    with pytest.raises(ValidationError) as err:
        spec_models.CampaignSpec.model_validate(doc)
    return spec_models.translate(err.value.errors()[0], doc)


@pytest.mark.parametrize("loc, key", [
    (("ice", "patches", 0, "length_m"), "[ice].patches[0].length_m"),
    (("campaign",), "[campaign]"),
    (("grid", "v_ref_mps", 1), "[grid].v_ref_mps[1]"),
    (("controller", "mpc", "W_e"), "[controller.mpc].W_e"),
    (("arms", "mpc-nodrift", "options", "beta_max_deg"), "[arms.mpc-nodrift].options.beta_max_deg"),
    (("loop", "noise", "e_m"), "[loop.noise].e_m"),
    (("loop", "latency_s"), "[loop].latency_s"),
    (("sensitivity", "parameters", "vehicle.C_r"), "[sensitivity].parameters.'vehicle.C_r'"),
    ((), ""),
])
def test_a_location_is_the_spec_key(loc, key):
    assert spec_key(loc) == key


def test_the_translator_names_the_key_of_a_pydantic_location():
    doc = data(**{"patch.length_m": "long"})
    with pytest.raises(ValidationError) as err:
        spec_models.CampaignSpec.model_validate(doc)
    first = err.value.errors()[0]
    assert first["loc"][:4] == ("ice", "patches", 0, "length_m")
    key, message = spec_models.translate(first, doc)
    assert key == "[ice].patches[0].length_m"
    assert message == ("must be a number, { uniform = [low, high] } or { normal = [mean, sd], "
                       "clip = [low, high] }, got 'long'")


@pytest.mark.parametrize("value, expect", [
    (12, Constant(12.0)),
    ({"uniform": [5, 15]}, Uniform(5.0, 15.0)),
    ({"normal": [10, 1]}, Normal(10.0, 1.0)),
    ({"normal": [10, 1], "clip": [8, 12]}, Normal(10.0, 1.0, 8.0, 12.0)),
])
def test_each_distribution_form_is_its_value(value, expect):
    assert TypeAdapter(spec_models.Distribution).validate_python(value) == expect
    if math.isfinite(expect.low):  # a length's support lies above 0
        assert campaign_from_data(data(**{"patch.length_m": value})).patches[0].length_m == expect


@pytest.mark.parametrize("value, message", [
    # a number
    (math.inf, "must be a finite number, got inf"),
    (0, "must be > 0 m, got 0"),
    (True, "must be a number, { uniform = [low, high] } or { normal = [mean, sd], clip = "
           "[low, high] }, got True"),
    # { uniform = [low, high] }
    ({"uniform": [15, 5]}, "uniform needs [low, high] with low <= high, got { uniform = [15, 5] }"),
    ({"uniform": [5, "x"]}, "must be { uniform = [low, high] } with finite numbers, got "
                            "{ uniform = [5, 'x'] }"),
    ({"uniform": [0, 5]}, "must be > 0 m over its whole support, got { uniform = [0, 5] }"),
    ({"uniform": [5, 15], "clip": [5, 15]}, "must be a number, { uniform = [low, high] } or "
                                            "{ normal = [mean, sd], clip = [low, high] }, got "
                                            "{ uniform = [5, 15], clip = [5, 15] }"),
    # { normal = [mean, sd], clip = [low, high] }
    ({"normal": [10, -1]}, "normal needs [mean, sd] with sd >= 0, got { normal = [10, -1] }"),
    ({"normal": [10, 1], "clip": [12, 8]}, "clip needs [low, high] with low <= high"),
    ({"normal": [10]}, "must be { normal = [mean, sd], clip = [low, high] } with finite numbers"),
    # not a distribution
    ([5, 10], "must be a number, { uniform = [low, high] } or { normal = [mean, sd], clip = "
              "[low, high] }, got [5, 10]"),
])
def test_each_distribution_form_is_refused_in_one_line(value, message):
    key, words = error(data(**{"patch.length_m": value}))
    assert key == "[ice].patches[0].length_m"
    assert words.startswith(message), words


def test_a_grid_axis_is_a_list_of_distinct_finite_numbers():
    campaign = campaign_from_data(data(**{"vehicle.m": [1900, 2000]}))
    assert campaign.vehicle == (("m", (1900.0, 2000.0)),) and len(campaign.vehicle_grid) == 2
    assert error(data(**{"vehicle.m": [1900, "x"]})) == (
        "[vehicle].m[1]", "must be a number, got 'x'")
    assert error(data(**{"vehicle.m": []})) == (
        "[vehicle].m", "must be a non-empty list of numbers (a grid axis), got []")
    assert error(data(**{"vehicle.m": [1900, 1900.0]})) == (
        "[vehicle].m", "must not repeat a value, got 1900 twice in [1900, 1900]")
    key, words = error(data(**{"vehicle.m": "heavy"}))
    assert key == "[vehicle].m"
    assert words.endswith("or a list of numbers (a grid axis), got 'heavy'")


def test_a_side_is_a_side_or_a_choice_of_sides():
    chosen = campaign_from_data(data(**{"patch.side": {"choice": ["left", "right"]}}))
    assert chosen.patches[0].side == Choice(("left", "right"))
    assert campaign_from_data(data(**{"patch.side": "left"})).patches[0].side == "left"
    assert error(data(**{"patch.side": "middle"})) == (
        "[ice].patches[0].side", "must be one of full, left, right, got 'middle'")
    assert error(data(**{"patch.side": {"choice": ["left", "up"]}})) == (
        "[ice].patches[0].side", "must be one of full, left, right, got 'up'")
    assert error(data(**{"patch.side": {"choice": []}})) == (
        "[ice].patches[0].side", "must be one of full, left, right or { choice = [...] } of "
                                 "them, got { choice = [] }")


def test_an_option_is_a_number_a_boolean_or_a_string_kept_as_written():
    campaign = campaign_from_data(data(**{"controller.esc": {"k_lk_radpm": 1, "x_la_m": 12.5}}))
    assert campaign.controller_options == (("esc", (("k_lk_radpm", 1), ("x_la_m", 12.5))),)
    assert isinstance(dict(campaign.controller_options[0][1])["k_lk_radpm"], int)
    assert error(data(**{"controller.esc": {"k_lk_radpm": [1]}})) == (
        "[controller.esc].k_lk_radpm", "must be a number, a boolean or a string, got [1]")


@pytest.mark.parametrize("changes, key, message", [
    ({"ice.sets": "100"}, "[ice].sets", "must be an integer in [1, 1000000], got '100'"),
    ({"campaign.run_timeout_s": 0}, "[campaign].run_timeout_s", "must be in (0, 86400] s, got 0"),
    ({"grid.v_ref_mps": [20, 90]}, "[grid].v_ref_mps[1]", "must be in (0, 60] m/s, got 90"),
    ({"scenario.kind": "s9"}, "[scenario].kind", "must be one of s1, s2, s3, got 's9'"),
    ({"campaign.seeed": 3}, "[campaign].seeed", "unknown key; allowed in [campaign]: name, seed, "
                                                "description, trace_every, run_timeout_s"),
    ({"extra.x": 1}, "[extra]", "unknown key; allowed in the file: campaign, scenario, ice, "),
])
def test_constraints_are_worded_from_the_field(changes, key, message):
    got = error(data(**changes))
    assert got[0] == key and got[1].startswith(message), got


def test_a_spec_as_data_is_the_spec_of_its_toml():
    doc = data(**{"patch.side": {"choice": ["left", "right"]},
                  "vehicle.C_r": {"uniform": [9e4, 1.3e5]},
                  "arms.soft": {"controller": "esc", "options": {"k_lk_radpm": 0.04}},
                  "loop.noise": {"e_m": 0.03}, "loop.latency_s": [0, 0.02]})
    doc["grid"]["controller"] = ["soft", "esc"]
    from_data = campaign_from_data(copy.deepcopy(doc), "d")
    assert tomllib.loads(from_data.text) == doc
    assert parse_campaign(to_toml(doc), "t").to_dict() == from_data.to_dict()
    with pytest.raises(SpecError, match=r"^d: \[ice\]\.patches\[0\]\.length_m: must be > 0 m"):
        campaign_from_data(data(**{"patch.length_m": -1}), "d")
