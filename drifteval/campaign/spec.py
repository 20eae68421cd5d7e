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

A number is a constant; ``{ uniform = [a, b] }`` draws uniformly from ``[a, b]``. Every error is
a :class:`SpecError` whose text names the file, the key and what is allowed, e.g.
``campaigns/x.toml: [grid].v_ref_mps: must be > 0 m/s, got -3``.
"""

from __future__ import annotations

import dataclasses
import math
import re
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from drifteval.scenario import friction, scenarios

SECTIONS = ("campaign", "scenario", "ice", "grid", "controller", "other")
CAMPAIGN_KEYS = ("name", "seed", "description", "trace_every")
ICE_KEYS = ("sets", "mu", "patches")
PATCH_KEYS = ("axle", "start_m", "length_m", "mu")
GRID_KEYS = ("controller", "v_ref_mps")
# make_scenario options a spec may set (the rest of a Scenario comes from the run).
SCENARIO_KEYS = ("kind", "distance_m", "abort_lat_err_m", "control_period_s", "base_mu",
                 "e_ref_m", "s0_m", "v0_mps", "max_time_s")  # fmt: skip
DISTRIBUTIONS = ("uniform",)
DISTRIBUTION_FORMS = "a number or { uniform = [low, high] }"
NAME_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")
MAX_SETS = 1_000_000


class SpecError(ValueError):
    """Bad campaign spec: ``<file>: <key>: <what is wrong and what is allowed>``."""

    def __init__(self, source: str, key: str, message: str) -> None:
        self.source, self.key, self.reason = source, key, message
        super().__init__(f"{source}: {key}: {message}" if key else f"{source}: {message}")


# -- typed spec -------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Constant:
    value: float

    def sample(self, rng) -> float:
        return self.value

    @property
    def low(self) -> float:
        return self.value

    @property
    def high(self) -> float:
        return self.value

    def to_json(self) -> float:
        return self.value


@dataclass(frozen=True)
class Uniform:
    low: float
    high: float

    def sample(self, rng) -> float:
        return float(rng.uniform(self.low, self.high))

    def to_json(self) -> dict[str, list[float]]:
        return {"uniform": [self.low, self.high]}


Distribution = Constant | Uniform


@dataclass(frozen=True)
class PatchSpec:
    """One ice patch of every set; ``start_m``, ``length_m`` and ``mu`` may be random."""

    axle: str
    start_m: Distribution
    length_m: Distribution
    mu: Distribution


@dataclass(frozen=True)
class Campaign:
    """A validated campaign spec (see the module docstring); ``source`` is the file it came from
    and ``text`` the TOML as given."""

    name: str
    seed: int
    kind: str
    scenario_options: tuple[tuple[str, float], ...]  # sorted (key, value) pairs of [scenario]
    sets: int
    patches: tuple[PatchSpec, ...]
    controllers: tuple[str, ...]
    v_ref_mps: tuple[float, ...]
    controller_options: tuple[tuple[str, tuple[tuple[str, Any], ...]], ...]  # per controller
    trace_every: int = 5
    description: str = ""
    # [other] (S3): sorted (OtherVehicle field, Distribution or tuple of grid values) pairs
    other: tuple[tuple[str, Any], ...] = ()
    source: str = dataclasses.field(default="<spec>", compare=False)
    text: str = dataclasses.field(default="", compare=False, repr=False)

    def options_for(self, controller: str) -> dict[str, Any]:
        return dict(dict(self.controller_options).get(controller, ()))

    @property
    def n_runs(self) -> int:
        return self.sets * len(self.other_grid) * len(self.controllers) * len(self.v_ref_mps)

    @property
    def other_grid(self) -> list[dict[str, float]]:
        """Every combination of the [other] grid axes (lists), in spec order; ``[{}]`` if none."""
        import itertools

        axes = [(k, v) for k, v in self.other if isinstance(v, tuple)]
        return [dict(zip([k for k, _ in axes], combo))
                for combo in itertools.product(*[v for _, v in axes])]  # fmt: skip

    def to_dict(self) -> dict[str, Any]:
        """The normalised spec as TOML-shaped JSON; equal dicts mean equal campaigns."""
        d = {
            "campaign": {"name": self.name, "seed": self.seed, "trace_every": self.trace_every,
                         "description": self.description},
            "scenario": {"kind": self.kind, **dict(self.scenario_options)},
            "ice": {
                "sets": self.sets,
                "patches": [
                    {"axle": p.axle, "start_m": p.start_m.to_json(),
                     "length_m": p.length_m.to_json(), "mu": p.mu.to_json()}
                    for p in self.patches
                ],
            },
            "grid": {"controller": list(self.controllers), "v_ref_mps": list(self.v_ref_mps)},
            "controller": {name: dict(opts) for name, opts in self.controller_options},
        }  # fmt: skip
        if self.other:  # only then, so the hash of a campaign without [other] is unchanged
            d["other"] = {k: list(v) if isinstance(v, tuple) else v.to_json()
                          for k, v in self.other}  # fmt: skip
        return d

    def spec_hash(self) -> str:
        from drifteval.campaign.expand import canonical_hash

        return canonical_hash(self.to_dict())


# -- loading ----------------------------------------------------------------------------------------


def load_campaign(path: str | Path) -> Campaign:
    """Read and validate the spec at ``path``; :class:`SpecError` for anything wrong with it."""
    path = Path(path)
    source = str(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise SpecError(source, "", "no such file") from None
    except (OSError, UnicodeDecodeError) as err:
        raise SpecError(source, "", f"cannot be read ({err})") from None
    return parse_campaign(text, source)


def parse_campaign(text: str, source: str = "<spec>") -> Campaign:
    """Validate TOML ``text``; ``source`` names it in error messages."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise SpecError(source, "", f"TOML syntax error: {err}") from None
    v = _Validator(source)
    v.keys("", data, SECTIONS, required=("campaign", "scenario", "grid"))

    camp = v.table("[campaign]", data["campaign"])
    v.keys("[campaign]", camp, CAMPAIGN_KEYS, required=("name", "seed"))
    name = v.string("[campaign].name", camp["name"])
    if not NAME_PATTERN.match(name) or len(name) > 100:
        v.fail("[campaign].name", "must be a folder name of letters, digits, '.', '_' and '-' "
               f"(at most 100, not starting with '.', '_' or '-'), got {name!r}")  # fmt: skip
    seed = v.integer("[campaign].seed", camp["seed"], low=0)
    trace_every = v.integer("[campaign].trace_every", camp.get("trace_every", 5), low=0)
    description = v.string("[campaign].description", camp.get("description", ""))

    scen = v.table("[scenario]", data["scenario"])
    v.keys("[scenario]", scen, SCENARIO_KEYS, required=("kind",))
    kind = v.string("[scenario].kind", scen["kind"])
    if kind not in scenarios.KINDS:
        v.fail("[scenario].kind", f"must be one of {', '.join(scenarios.KINDS)}, got {kind!r}")
    options = {}
    for key in SCENARIO_KEYS[1:]:
        if key in scen:
            options[key] = v.number(f"[scenario].{key}", scen[key])

    grid = v.table("[grid]", data["grid"])
    v.keys("[grid]", grid, GRID_KEYS, required=GRID_KEYS)
    from drifteval.control.registry import CONTROLLERS

    controllers = v.unique_list("[grid].controller", grid["controller"], "controller names")
    for c in controllers:
        if not isinstance(c, str) or c not in CONTROLLERS:
            v.fail("[grid].controller", f"must list controllers from {', '.join(CONTROLLERS)}, "
                   f"got {c!r}")  # fmt: skip
    speeds = v.unique_list("[grid].v_ref_mps", grid["v_ref_mps"], "speeds in m/s")
    speeds = [v.number("[grid].v_ref_mps", s) for s in speeds]
    for s in speeds:
        if s <= 0.0:
            v.fail("[grid].v_ref_mps", f"must be > 0 m/s, got {s:g}")
        if s > scenarios.MAX_V_REF_MPS:
            v.fail("[grid].v_ref_mps", f"must be at most {scenarios.MAX_V_REF_MPS:g} m/s, "
                   f"got {s:g}")  # fmt: skip
    if len(set(speeds)) != len(speeds):
        v.fail("[grid].v_ref_mps", f"must not repeat a speed, got {speeds}")

    ice = v.table("[ice]", data.get("ice", {"sets": 1, "patches": []}))
    v.keys("[ice]", ice, ICE_KEYS, required=("sets",))
    sets = v.integer("[ice].sets", ice["sets"], low=1, high=MAX_SETS)
    default_mu = v.distribution("[ice].mu", ice.get("mu", friction.ICE_MU))
    raw_patches = ice.get("patches", [])
    if not isinstance(raw_patches, list):
        v.fail("[ice].patches", f"must be a list of tables with keys {', '.join(PATCH_KEYS)}, "
               f"got {_show(raw_patches)}")  # fmt: skip
    if len(raw_patches) > friction.MAX_PATCHES:
        v.fail("[ice].patches", f"takes at most {friction.MAX_PATCHES} patches, "
               f"got {len(raw_patches)}")  # fmt: skip
    patches = []
    for j, raw in enumerate(raw_patches):
        key = f"[ice].patches[{j}]"
        raw = v.table(key, raw)
        v.keys(key, raw, PATCH_KEYS, required=("axle", "start_m", "length_m"))
        axle = v.string(f"{key}.axle", raw["axle"])
        if axle not in friction.AXLES:
            v.fail(f"{key}.axle", f"must be one of {', '.join(friction.AXLES)}, got {axle!r}")
        start = v.distribution(f"{key}.start_m", raw["start_m"])
        length = v.distribution(f"{key}.length_m", raw["length_m"])
        mu = v.distribution(f"{key}.mu", raw["mu"]) if "mu" in raw else default_mu
        if length.low <= 0.0:
            v.fail(f"{key}.length_m", f"must be > 0 m, got {_show(raw['length_m'])}")
        if not (0.0 < mu.low and mu.high <= friction.MAX_MU):
            v.fail(f"{key}.mu" if "mu" in raw else "[ice].mu",
                   f"must be in (0, {friction.MAX_MU:g}], got {_show(mu.to_json())}")
        patches.append(PatchSpec(axle, start, length, mu))

    other = _parse_other(v, data.get("other"), kind)

    ctrl_tables = v.table("[controller]", data.get("controller", {}))
    v.keys("[controller]", ctrl_tables, tuple(CONTROLLERS))
    controller_options = []
    for cname in sorted(ctrl_tables):
        opts = v.table(f"[controller.{cname}]", ctrl_tables[cname])
        for okey, oval in opts.items():
            if not isinstance(oval, (bool, int, float, str)):
                v.fail(f"[controller.{cname}].{okey}", f"must be a number, a boolean or a "
                       f"string, got {_show(oval)}")  # fmt: skip
        controller_options.append((cname, tuple(sorted(opts.items()))))

    campaign = Campaign(
        name=name, seed=seed, kind=kind, scenario_options=tuple(sorted(options.items())),
        sets=sets, patches=tuple(patches), controllers=tuple(controllers),
        v_ref_mps=tuple(speeds), controller_options=tuple(controller_options),
        trace_every=trace_every, description=description, other=other, source=source,
        text=text,
    )  # fmt: skip
    _check_scenarios(campaign, v)
    _check_controllers(campaign, v)
    return campaign


def _parse_other(v: _Validator, raw: Any, kind: str) -> tuple[tuple[str, Any], ...]:
    """[other]: OtherVehicle fields as a number, a distribution or a list of numbers."""
    if raw is None:
        return ()
    raw = v.table("[other]", raw)
    if kind != "s3":
        v.fail("[other]", f"describes the oncoming car of kind s3 only, got kind {kind!r}")
    fields = tuple(f.name for f in dataclasses.fields(scenarios.OtherVehicle))
    v.keys("[other]", raw, fields)
    out = []
    for key, value in raw.items():
        if isinstance(value, list):
            values = [v.number(f"[other].{key}", x) for x in v.unique_list(
                f"[other].{key}", value, "numbers")]  # fmt: skip
            if len(set(values)) != len(values):
                v.fail(f"[other].{key}", f"must not repeat a value, got {_show(value)}")
            out.append((key, tuple(values)))
        else:
            out.append((key, v.distribution(f"[other].{key}", value)))
    return tuple(sorted(out))


def other_extremes(campaign: Campaign) -> list[dict[str, float]]:
    """The [other] settings at the low and the high end of every entry (for validation)."""
    lows = {k: (min(x) if isinstance(x, tuple) else x.low) for k, x in campaign.other}
    highs = {k: (max(x) if isinstance(x, tuple) else x.high) for k, x in campaign.other}
    return [lows, highs] if campaign.other else [{}]


# -- cross-field checks -----------------------------------------------------------------------------


def _check_scenarios(campaign: Campaign, v: _Validator) -> None:
    """Build one scenario per speed with the patches at their extremes: what Scenario rejects
    (e.g. ``s0_m + distance_m`` beyond the road) becomes a spec error here, not a failed run."""
    for speed in campaign.v_ref_mps:
        try:
            scen = scenarios.make_scenario(campaign.kind, speed, patches=(),
                                           **dict(campaign.scenario_options))  # fmt: skip
        except ValueError as err:
            key, reason = _scenario_key(str(err))
            v.fail(key, reason)
        for other in other_extremes(campaign) if campaign.other else ():
            try:
                scenarios.make_scenario(campaign.kind, speed, patches=(), other=other,
                                        **dict(campaign.scenario_options))  # fmt: skip
            except ValueError as err:
                v.fail("[other]", f"{err} (with {_show(other)})")
    road = scen.road
    for j, p in enumerate(campaign.patches):
        key = f"[ice].patches[{j}]"
        if p.start_m.low < 0.0:
            v.fail(f"{key}.start_m", f"must be >= 0 m (the road runs from 0 to "
                   f"{road.length_m:g} m), got {_show(p.start_m.to_json())}")  # fmt: skip
        end = p.start_m.high + p.length_m.high
        if end > road.length_m:
            v.fail(key, f"can end at s = {end:g} m, beyond the road (s from 0 to "
                   f"{road.length_m:g} m): start_m + length_m must be <= {road.length_m:g}")


def _scenario_key(message: str) -> tuple[str, str]:
    """``scenario distance_m must be > 0 m, got -3`` -> (``[scenario].distance_m``, ``must ...``)."""
    m = re.match(r"scenario (\w+) \+ (\w+) (.*)$", message)  # s0_m + distance_m ...
    if m:
        return f"[scenario].{m.group(2)}", f"{m.group(1)} + {m.group(2)} {m.group(3)}"
    m = re.match(r"scenario (\w+) (.*)$", message)
    if m and m.group(1) in SCENARIO_KEYS:
        return f"[scenario].{m.group(1)}", m.group(2)
    return "[scenario]", message


def _check_controllers(campaign: Campaign, v: _Validator) -> None:
    """Each factory accepts its options (the MPC's only builds an options object here)."""
    from drifteval.control.registry import make_controller

    scen = scenarios.make_scenario(campaign.kind, campaign.v_ref_mps[0], patches=(),
                                   **dict(campaign.scenario_options))  # fmt: skip
    for name, opts in campaign.controller_options:
        if not opts:
            continue
        allowed = controller_option_names(name)
        unknown = sorted(set(dict(opts)) - set(allowed)) if allowed else []
        if unknown:
            v.fail(f"[controller.{name}].{unknown[0]}",
                   f"unknown option; allowed: {', '.join(allowed)}")
        try:
            make_controller(name, scen, **dict(opts))
        except (TypeError, ValueError) as err:
            v.fail(f"[controller.{name}]", f"rejected by the {name} factory: {err}")


def controller_option_names(name: str) -> tuple[str, ...]:
    """Option names of a registered controller's factory, where they are a dataclass's fields."""
    try:
        if name == "esc":
            from drifteval.control.esc import ESCGains

            return tuple(f.name for f in dataclasses.fields(ESCGains))
        if name == "mpc":
            from drifteval.control.mpc.params import MPCParams

            return tuple(f.name for f in dataclasses.fields(MPCParams))
    except (ImportError, TypeError):
        pass
    return ()


# -- validation helpers -----------------------------------------------------------------------------


def _show(value: Any) -> str:
    if isinstance(value, str):
        return repr(value)
    if isinstance(value, float):
        return f"{value:g}"
    if isinstance(value, dict):
        return "{ " + ", ".join(f"{k} = {_show(x)}" for k, x in value.items()) + " }"
    if isinstance(value, list):
        return "[" + ", ".join(_show(x) for x in value) + "]"
    return repr(value)


class _Validator:
    def __init__(self, source: str) -> None:
        self.source = source

    def fail(self, key: str, message: str):
        raise SpecError(self.source, key, message)

    def keys(self, where: str, table: dict, allowed: tuple[str, ...],
             required: tuple[str, ...] = ()) -> None:  # fmt: skip
        for key in table:
            if key not in allowed:
                name = f"[{key}]" if not where and isinstance(table[key], dict) else _join(where, key)
                self.fail(name, f"unknown key; allowed in {where or 'the file'}: "
                          f"{', '.join(allowed)}")  # fmt: skip
        for key in required:
            if key not in table:
                self.fail(_join(where, key), "is required")

    def table(self, key: str, value: Any) -> dict:
        if not isinstance(value, dict):
            self.fail(key, f"must be a table, got {_show(value)}")
        return value

    def string(self, key: str, value: Any) -> str:
        if not isinstance(value, str):
            self.fail(key, f"must be a string, got {_show(value)}")
        return value

    def integer(self, key: str, value: Any, low: int | None = None,
                high: int | None = None) -> int:  # fmt: skip
        if isinstance(value, bool) or not isinstance(value, int):
            self.fail(key, f"must be an integer{_range(low, high)}, got {_show(value)}")
        if (low is not None and value < low) or (high is not None and value > high):
            self.fail(key, f"must be an integer{_range(low, high)}, got {value}")
        return value

    def number(self, key: str, value: Any) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            self.fail(key, f"must be a number, got {_show(value)}")
        if not math.isfinite(value):
            self.fail(key, f"must be a finite number, got {value}")
        return float(value)

    def unique_list(self, key: str, value: Any, what: str) -> list:
        if not isinstance(value, list) or not value:
            self.fail(key, f"must be a non-empty list of {what}, got {_show(value)}")
        return value

    def distribution(self, key: str, value: Any) -> Distribution:
        if isinstance(value, dict):
            if len(value) != 1 or next(iter(value)) not in DISTRIBUTIONS:
                self.fail(key, f"must be {DISTRIBUTION_FORMS}, got {_show(value)}")
            bounds = value["uniform"]
            ok = isinstance(bounds, list) and len(bounds) == 2 and all(
                isinstance(b, (int, float)) and not isinstance(b, bool) and math.isfinite(b)
                for b in bounds
            )
            if not ok or bounds[0] > bounds[1]:
                self.fail(key, f"uniform needs [low, high] with low <= high, got {_show(value)}")
            return Uniform(float(bounds[0]), float(bounds[1]))
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            self.fail(key, f"must be {DISTRIBUTION_FORMS}, got {_show(value)}")
        return Constant(self.number(key, value))


def _join(where: str, key: str) -> str:
    return f"{where}.{key}" if where else (f"[{key}]" if key in SECTIONS else key)


def _range(low: int | None, high: int | None) -> str:
    if low is not None and high is not None:
        return f" in [{low}, {high}]"
    return f" >= {low}" if low is not None else ""
