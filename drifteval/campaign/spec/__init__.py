"""Campaign specs: a TOML file, parsed once and validated into frozen dataclasses.

A spec names the scenario, the random ice patches and the grid of controllers and reference
speeds (paper Sec. VI-B: 100 sets of front / rear / both-axle patches with lengths uniform in
5-15 m, simulated with MPC and ESC at 15, 20 and 25 m/s)::

    [campaign]
    name = "paper-table1"          # results/<name>/; letters, digits, '.', '_', '-'
    seed = 2025                    # ice set i comes from (seed, i) alone
    trace_every = 5                # keep every 5th control step in traces (10 Hz); optional

    [scenario]
    kind = "s2"                    # drifteval.scenario.scenarios.KINDS
    distance_m = 800               # any other make_scenario field is optional, e.g. base_mu

    [ice]
    sets = 100
    mu = 0.1                       # default for the patches; a number or a distribution
    patches = [ { axle = "front", start_m = 147, length_m = { uniform = [5, 15] } }, ... ]

    [grid]
    controller = ["mpc", "esc"]
    v_ref_mps = [15, 20, 25]

    [controller.mpc]               # optional: options for the controller's registry factory
    W_e = 1.0

    [other]                        # kind = "s3" only: the oncoming car (OtherVehicle fields)
    ice_s_m = [480, 490, 500]      # a list is a grid axis: every value, crossed with the others
    reaction_delay_s = { uniform = [0.2, 0.3] }   # a distribution is drawn per set (seeded)

    [vehicle]                      # optional: the car (drifteval.vehicle.params.VehicleParams)
    preset = "lc500"               # a named parameter set (PRESETS); the default
    C_r = { uniform = [90e3, 130e3] }          # any field: a number, a list (grid axis) or a
    h_cg = { normal = [0.48, 0.03], clip = [0.4, 0.56] }   # distribution drawn per set

    [belief]                       # optional: the car the controllers are built with
    C_r = { relative = 0.8 }       # a factor on the true value; { add = D } adds D, { value =
    m = { relative = [0.9, 1.1] }  # V } is V (drifteval.vehicle.belief); same value forms

    [loop]                         # optional: the control loop (drifteval.scenario.loop)
    latency_s = [0, 0.02, 0.04]    # a number, a list (grid axis) or a distribution per set
    jitter_s = { uniform = [0, 0.005] }        # per control step, from the set's loop seed
    [loop.noise]                   # sensor noise, standard deviation per channel
    beta_deg = 0.3                 # (CHANNELS: beta_deg, r_radps, V_mps, e_m, dphi_deg, s_m,
    e_m = 0.03                     #  omega_radps, delta_deg); same value forms
    [loop.bias]                    # a constant offset per channel, same keys and forms

    [arms.mpc-nodrift]             # optional: a named (controller, options) pair
    controller = "mpc"             # a built-in name, an entry point or "package.module:factory"
    options = { beta_max_deg = 10 }
    belief = {}                    # optional: the arm's own beliefs ({}: the true car)

    [report]
    baseline = "esc"               # the arm every other arm is tested against (default: esc)

    [sensitivity]                  # optional: a screening design instead of random sets
    method = "morris"              # Morris elementary effects (SALib), seeded by [campaign].seed
    trajectories = 10              # r; the design has r (k + 1) points, one set each
    levels = 4
    parameters = { "vehicle.C_r" = [80e3, 140e3], "mpc.W_e" = [1, 20],
                   "scenario.base_mu" = [0.3, 0.5], "ice.patches[1].length_m" = [5, 25] }

    [failure]                      # optional: what a failure is (drifteval.sim.metrics.EVENTS)
    event = ["departed", "spun"]   # one event or a list: any of them; default "departed"
    spin_limit_deg = 90            # the sideslip beyond which a run has spun

    [search]                       # optional, instead of [sensitivity]: falsification of one
    arm = "mpc"                    # arm over the random values; default: the grid's first
    method = "tpe"                 # cmaes, tpe, sobol or random
    runs = 200                     # points per grid point; batch = 8 per round; seed

    [estimate]                     # or: P(failure) under the spec's distributions
    arm = "mpc"                    # drives the proposal; arms (default all) run on its draws
    method = "ce"                  # cross-entropy importance sampling, or "mc"
    runs_per_stage = 500           # and elite_fraction, target_rel_halfwidth, max_runs, seed

    [[fixed_sets]]                 # or: set 0 given, not drawn (one table per set)
    "ice.patches[0].length_m" = 12.5              # every random parameter, inside its support
    "loop.seed" = 1234                            # with a [loop]: the set's noise seed

``[grid] controller`` lists arms: an ``[arms.X]`` name or a bare controller reference (an arm
of that controller with the options of ``[controller.NAME]``, if any; an ``[arms.X]`` of a
controller NAME starts from ``[controller.NAME]`` too, its own options winning).

Values: a number is a constant; ``{ uniform = [a, b] }`` draws uniformly from ``[a, b]``;
``{ normal = [mean, sd], clip = [lo, hi] }`` draws a normal value, clipped. A distribution is
drawn per set from the campaign seed and the set index alone, so every arm and speed meets the
same ice, friction and car in set i. ``[scenario] base_mu`` and ``[ice] mu`` take the same
forms; a list is a grid axis only in ``[vehicle]``, ``[other]`` and ``[loop]`` (a drawn latency
is rounded to the 1 ms plant step; a given one must be a whole number of steps). A patch's
``side`` is ``full``, ``left``, ``right`` or ``{ choice = [...] }`` of them (drawn per set); or
its ``e_m`` a band ``[e_from, e_to]`` of lateral offsets in m, each a number or a distribution.

The sets come from one of: random draws (``[ice] sets``), a screening design ([sensitivity]), a
search's or an estimate's stages (which decide their number: ``sets`` is 0 as parsed and
``[ice] sets`` is refused) or ``[[fixed_sets]]``; the last three address the random parameters
(:meth:`Campaign.random_parameters`, named as [sensitivity] names them).

The tables are validated by the pydantic models of :mod:`.models` (shape, types, bounds and
the value forms), then by the checks of :mod:`.checks` (what joins sections: the arms, the
scenario at every corner of the varied ranges, the patches on the road), :mod:`.sets` (how the
sets are chosen), :mod:`.controllers` (the arms' controllers) and :mod:`.beliefs`; a spec given
as data rather than TOML takes the same path (:func:`campaign_from_data`). The dataclasses it
gives are :mod:`.types`'. Every error is
a :class:`SpecError` whose text names the file, the key and what is allowed, e.g.
``campaigns/x.toml: [grid].v_ref_mps[1]: must be in (0, 60] m/s, got -3``; a distribution whose
support leaves a field's valid range is refused.

A controller named by an import path is code, like a Makefile's commands: checking its options
means importing its module and calling its factory. Only a launch does that (the default of
:func:`parse_campaign`, or :func:`check_code` after a parse that left it out); reading a spec to
list its runs or a results folder's spec to make its tables never imports it
(:func:`code_arms`, :func:`code_note`).
"""

from __future__ import annotations

import json
import math
import tomllib
from pathlib import Path
from typing import Any

from drifteval.campaign.spec.checks import other_extremes, stored_road
from drifteval.campaign.spec.controllers import (check_code, code_arms, code_arms_of_spec,
                                                 code_note, controller_option_names,
                                                 import_line)
from drifteval.campaign.spec.types import (CHECK_ALL, CHECK_INSTALLED, DEFAULT_BASELINE,
                                           DISTRIBUTION_FORMS, ESTIMATE_METHODS, FAILURE_EVENTS,
                                           LOOP_SEED, MAX_RUN_TIMEOUT_S, MAX_SETS, MAX_TIME_S,
                                           NAME_PATTERN, PATCH_PARAMETER, PATCH_SIDE,
                                           SEARCH_METHODS, SECTIONS, SENSITIVITY_METHODS, Arm,
                                           Campaign, Choice, Constant, Distribution,
                                           EstimateSpec, Failure, Normal, PatchSpec, Search,
                                           Sensitivity, SpecError, Uniform, controller_checks,
                                           loop_jitter, resolve_baseline)

__all__ = [
    "CHECK_ALL", "CHECK_INSTALLED", "DEFAULT_BASELINE", "DISTRIBUTION_FORMS", "ESTIMATE_METHODS",
    "FAILURE_EVENTS", "LOOP_SEED", "MAX_RUN_TIMEOUT_S", "MAX_SETS", "MAX_TIME_S", "NAME_PATTERN",
    "PATCH_PARAMETER", "PATCH_SIDE", "SEARCH_METHODS", "SECTIONS", "SENSITIVITY_METHODS", "Arm",
    "Campaign", "Choice", "Constant", "Distribution", "EstimateSpec", "Failure", "Normal",
    "PatchSpec", "Search", "Sensitivity", "SpecError", "Uniform", "campaign_from_data",
    "check_code", "code_arms", "code_arms_of_spec", "code_note", "controller_option_names",
    "import_line", "load_campaign", "loop_jitter", "other_extremes", "parse_campaign",
    "resolve_baseline", "stored_road", "to_toml",
]


def load_campaign(path: str | Path, *, check_controllers: str | bool = CHECK_ALL) -> Campaign:
    """Read and validate the spec at ``path``; :class:`SpecError` for anything wrong with it
    (``check_controllers``: see :func:`parse_campaign`)."""
    path = Path(path)
    source = str(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise SpecError(source, "", "no such file") from None
    except (OSError, UnicodeDecodeError) as err:
        raise SpecError(source, "", f"cannot be read ({err})") from None
    return parse_campaign(text, source, check_controllers=check_controllers)


def parse_campaign(text: str, source: str = "<spec>", *,
                   check_controllers: str | bool = CHECK_ALL) -> Campaign:
    """Validate TOML ``text``; ``source`` names it in error messages. ``check_controllers``:

    - ``"all"`` (the default, what a launch checks): also build each arm's controller from its
      options, importing the module of an arm that names an import path;
    - ``"installed"``: only the arms of built-in and entry-point controllers; an import-path
      arm's options (and its [sensitivity] ranges) are left to :func:`check_code`, run by the
      launch. It is how a results folder's spec is read back
      (:func:`drifteval.campaign.folder.load_folder_campaign`): a folder may come from someone
      else, and reading it must run none of their code (``True``, its former spelling, is
      deprecated);
    - ``False``: no controller is built (a spec read back only to make its tables: it was
      checked when the folder was made, and a plugin since removed does not hide them)."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise SpecError(source, "", f"TOML syntax error: {err}") from None
    return campaign_from_data(data, source, text=text, check_controllers=check_controllers)


def campaign_from_data(data: dict[str, Any], source: str = "<spec>", *, text: str | None = None,
                       check_controllers: str | bool = CHECK_ALL) -> Campaign:
    """Validate a spec given as data: the tables a TOML spec reads as (``{"campaign": {"name":
    ...}, "grid": {...}, ...}``), validated as :func:`parse_campaign` validates its text.
    ``text`` is the campaign's spec as written (what a results folder stores and reads back);
    None: :func:`to_toml` of ``data``."""
    check_controllers = controller_checks(check_controllers)
    # pydantic is imported by the first parse, not by every module that uses a Campaign
    from drifteval.campaign.spec import checks, models

    model = models.validate(data, source)
    campaign = checks.campaign_of(model, source, to_toml(data) if text is None else text,
                                  load_code=check_controllers == CHECK_ALL)
    checks.check_campaign(campaign, check_controllers=check_controllers)
    return campaign


# -- writing a spec -------------------------------------------------------------------------


def to_toml(data: dict[str, Any]) -> str:
    """TOML text of a spec's tables that reads back as ``data``: each section a ``[table]``, a
    table of tables (``arms``, ``controller``, ``loop`` of ``noise`` and ``bias``) one
    ``[section.name]`` each, any other table (a value form, options) inline."""
    lines = [f"{_toml_key(k)} = {_toml_value(v)}" for k, v in data.items()
             if not isinstance(v, dict)]
    for section, body in data.items():
        if not isinstance(body, dict):
            continue
        nested = bool(body) and all(isinstance(v, dict) and not _FORMS & set(v)
                                    for v in body.values())
        parts = [((section, name), table) for name, table in body.items()] if nested else [
            ((section,), body)]
        for path, table in parts:
            lines += ["", f"[{'.'.join(map(_toml_key, path))}]"]
            lines += [f"{_toml_key(k)} = {_toml_value(v)}" for k, v in table.items()]
    return "\n".join(lines).lstrip("\n") + "\n"


_FORMS = {"uniform", "normal", "choice"}  # a table of these keys is a value, written inline


def _toml_key(key: str) -> str:
    bare = key and all(c.isascii() and (c.isalnum() or c in "_-") for c in key)
    return key if bare else _toml_string(key)


def _toml_string(text: str) -> str:
    # JSON's escapes are TOML's; DEL is the one character TOML wants escaped and JSON does not
    return json.dumps(text, ensure_ascii=False).replace("\x7f", "\\u007f")


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value) if math.isfinite(value) else ("nan" if value != value else
                                                         "inf" if value > 0 else "-inf")
    if isinstance(value, int):
        return str(value)
    if isinstance(value, str):
        return _toml_string(value)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in value) + "]"
    if isinstance(value, dict):
        return "{ " + ", ".join(f"{_toml_key(k)} = {_toml_value(x)}"
                                for k, x in value.items()) + " }"
    raise TypeError(f"not a TOML value: {value!r}")
