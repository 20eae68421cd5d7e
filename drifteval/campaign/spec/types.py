"""The typed campaign spec: the frozen dataclasses a parse produces
(:mod:`drifteval.campaign.spec` reads the TOML, :mod:`.models` validates its shape,
:mod:`.checks` what joins its parts), the error every refusal is, the one way a spec location
is written in it, and which controllers a parse builds (:data:`CHECK_ALL`,
:data:`CHECK_INSTALLED`)."""

from __future__ import annotations

import dataclasses
import itertools
import math
import re
from dataclasses import dataclass
from typing import Any

from drifteval.scenario import loop as loop_config
from drifteval.sim import metrics
from drifteval.vehicle import params as vehicle_params

SECTIONS = ("campaign", "scenario", "ice", "grid", "controller", "other", "vehicle", "belief",
            "loop",
            "arms", "report", "sensitivity", "road", "failure", "search", "estimate",
            "fixed_sets")
# what a [sensitivity.parameters] name may address: "vehicle.<field>", "<arm>.<option>",
# "scenario.base_mu", "ice.patches[<j>].<start_m|length_m|mu>", "other.<field>" (S3),
# "loop.latency_s", "loop.noise.<channel>", "loop.bias.<channel>"
PATCH_PARAMETER = re.compile(r"ice\.patches\[(\d+)\]\.(start_m|length_m|mu)")
# a patch's side drawn per set ({ choice = [...] }): a random parameter of a search, an estimate
# and [[fixed_sets]], whose value is one of the choice's sides
PATCH_SIDE = re.compile(r"ice\.patches\[(\d+)\]\.side")
SENSITIVITY_METHODS = ("morris",)
FAILURE_EVENTS = tuple(metrics.EVENTS)  # departed, off_road, collided, spun
SEARCH_METHODS = ("cmaes", "tpe", "sobol", "random")  # optuna's samplers
ESTIMATE_METHODS = ("ce", "mc")  # cross-entropy importance sampling, plain Monte Carlo
MAX_SEARCH_RUNS = 100_000  # points per grid point
MIN_STAGE_RUNS = 20  # an elite of 10 % needs a few runs to refit from
MAX_ESTIMATE_RUNS = 10**7  # per grid point: beyond it a typo, not a study
# a fixed set's noise and jitter seed (a LoopConfig seed), beside its random parameters
LOOP_SEED = "loop.seed"
MAX_LOOP_SEED = 2**32 - 1
# a clipped normal with less of its mass inside the clip has no density to sample or weigh
# (drifteval.analysis.proposals.MIN_CONTINUOUS_MASS, which the campaign layer may not import)
MIN_CONTINUOUS_MASS = 1e-12
MAX_RUN_TIMEOUT_S = 86_400.0  # a day: beyond it a typo, not a run
MAX_TIME_S = 3_600.0  # simulated seconds; an 800 m run at 25 m/s lasts 32 s
NAME_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*")  # used with fullmatch
MAX_SETS = 1_000_000
DISTRIBUTION_FORMS = ("a number, { uniform = [low, high] } or "
                      "{ normal = [mean, sd], clip = [low, high] }")
# The tables a location names in its [header]: "[controller.mpc].W_e", "[arms.x].options.k",
# "[loop.noise].e_m" (None: any name), unlike "[ice].patches[0].mu" or "[vehicle].m".
TABLES = (("controller", None), ("arms", None), ("loop", "noise"), ("loop", "bias"))


# A parse's check_controllers: build every arm's controller, importing import paths (what a
# launch checks), or only the built-in and installed (entry-point) ones; False builds none.
CHECK_ALL, CHECK_INSTALLED = "all", "installed"
CONTROLLER_CHECKS = (CHECK_ALL, CHECK_INSTALLED, False)


def controller_checks(given: str | bool) -> str | bool:
    """``given`` as one of :data:`CONTROLLER_CHECKS`: ``True``, the former spelling of
    ``"installed"``, with a :class:`DeprecationWarning`; :class:`ValueError` for anything
    else."""
    if given is True:
        from drifteval._deprecation import warn_deprecated

        warn_deprecated("check_controllers=True", f'check_controllers="{CHECK_INSTALLED}"',
                        stacklevel=4)
        return CHECK_INSTALLED
    if given not in CONTROLLER_CHECKS:
        raise ValueError(f"check_controllers must be {CHECK_ALL!r}, {CHECK_INSTALLED!r} or "
                         f"False, got {given!r}")
    return given


class SpecError(ValueError):
    """Bad campaign spec: ``<file>: <key>: <what is wrong and what is allowed>``."""

    def __init__(self, source: str, key: str, message: str) -> None:
        self.source, self.key, self.reason = source, key, message
        super().__init__(f"{source}: {key}: {message}" if key else f"{source}: {message}")


def spec_key(loc: tuple, tables: tuple = TABLES) -> str:
    """A location in the spec (a path of table keys and list indices, as pydantic reports one)
    as an error names it: ``("ice", "patches", 0, "length_m")`` is ``[ice].patches[0].length_m``,
    ``("arms", "x", "options", "k")`` is ``[arms.x].options.k`` (``tables``: the two-level
    headers); a key with a dot in it is quoted."""
    if not loc:
        return ""
    n = 2 if len(loc) > 1 and any(loc[0] == a and b in (None, loc[1]) for a, b in tables) else 1
    out = "[" + ".".join(map(str, loc[:n])) + "]"
    for part in loc[n:]:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += f".{part!r}" if "." in part else f".{part}"
    return out


def fail(source: str, loc: tuple, message: str):
    """Refuse the spec ``source`` at ``loc`` (:func:`spec_key`) with ``message``."""
    raise SpecError(source, spec_key(loc), message)


def show(value: Any) -> str:
    """A value as an error message quotes it, close to how the TOML wrote it."""
    if isinstance(value, str):
        return repr(value)
    if isinstance(value, float):
        return f"{value:g}"
    if isinstance(value, dict):
        inside = ", ".join(f"{k} = {show(x)}" for k, x in value.items())
        return f"{{ {inside} }}" if value else "{}"
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(show(x) for x in value) + "]"
    return repr(value)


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


@dataclass(frozen=True)
class Normal:
    """A normal value, clipped to ``[low, high]`` (infinite ends when unclipped)."""

    mean: float
    sd: float
    low: float = -math.inf
    high: float = math.inf

    def sample(self, rng) -> float:
        return float(min(max(rng.normal(self.mean, self.sd), self.low), self.high))

    def to_json(self) -> dict[str, list[float]]:
        d: dict[str, list[float]] = {"normal": [self.mean, self.sd]}
        if math.isfinite(self.low) or math.isfinite(self.high):
            d["clip"] = [self.low, self.high]
        return d


Distribution = Constant | Uniform | Normal


@dataclass(frozen=True)
class Choice:
    """One of ``values`` (strings), drawn with equal chances per set: a patch's ``side``."""

    values: tuple[str, ...]

    def sample(self, rng) -> str:
        return self.values[int(rng.integers(len(self.values)))]

    def to_json(self) -> dict[str, list[str]]:
        return {"choice": list(self.values)}


@dataclass(frozen=True)
class Arm:
    """A named (controller, options) pair: one arm of the comparison."""

    name: str
    controller: str  # a controller reference (drifteval.control.registry)
    options: tuple[tuple[str, Any], ...] = ()  # sorted (name, value) pairs
    description: str = ""
    # the arm's own beliefs, replacing the campaign's [belief] (None: the campaign's; (): the
    # true car): as Campaign.belief
    belief: tuple[tuple[str, tuple[str, Any]], ...] | None = None


@dataclass(frozen=True)
class Sensitivity:
    """A screening design: set ``i`` of the campaign is design point ``i``
    (:func:`drifteval.campaign.expand.design_point`), every parameter inside its range."""

    method: str
    trajectories: int
    levels: int
    parameters: tuple[tuple[str, float, float], ...]  # (name, low, high) in spec order

    @property
    def n_points(self) -> int:
        return self.trajectories * (len(self.parameters) + 1)

    def to_json(self) -> dict[str, Any]:
        return {"method": self.method, "trajectories": self.trajectories, "levels": self.levels,
                "parameters": {n: [lo, hi] for n, lo, hi in self.parameters}}


@dataclass(frozen=True)
class Failure:
    """[failure]: a run fails when any of ``events`` happened (each negative margin,
    :data:`drifteval.sim.metrics.EVENTS`); ``spin_limit_deg`` is the sideslip beyond which a
    run has spun."""

    events: tuple[str, ...] = ("departed",)
    spin_limit_deg: float = metrics.SPIN_LIMIT_DEG

    def to_json(self) -> dict[str, Any]:
        return {"event": list(self.events), "spin_limit_deg": self.spin_limit_deg}


@dataclass(frozen=True)
class Search:
    """[search]: falsification of ``arm``, ``runs`` points per grid point over every random
    parameter (:meth:`Campaign.random_parameters`), ``batch`` asked per round, by ``method``
    seeded with ``seed``."""

    arm: str
    method: str
    runs: int
    batch: int
    seed: int

    def to_json(self) -> dict[str, Any]:
        return {"arm": self.arm, "method": self.method, "runs": self.runs, "batch": self.batch,
                "seed": self.seed}


@dataclass(frozen=True)
class EstimateSpec:
    """[estimate]: P(failure) per grid point under the spec's own distributions, by ``method``
    (``ce``: stages of ``runs_per_stage`` draws from a proposal refit to the ``elite_fraction``
    of ``arm``'s lowest margins; ``mc``: plain Monte Carlo), until the interval's half-width is
    ``target_rel_halfwidth`` of P or ``max_runs`` draws were made; every arm of ``arms`` (``arm``
    first, then grid order) runs on the same draws."""

    arm: str
    arms: tuple[str, ...]
    method: str
    runs_per_stage: int
    elite_fraction: float
    target_rel_halfwidth: float
    max_runs: int
    seed: int

    def to_json(self) -> dict[str, Any]:
        return {"arm": self.arm, "arms": list(self.arms), "method": self.method,
                "runs_per_stage": self.runs_per_stage, "elite_fraction": self.elite_fraction,
                "target_rel_halfwidth": self.target_rel_halfwidth, "max_runs": self.max_runs,
                "seed": self.seed}


@dataclass(frozen=True)
class PatchSpec:
    """One ice patch of every set; ``start_m``, ``length_m`` and ``mu`` may be random."""

    axle: str
    start_m: Distribution
    length_m: Distribution
    mu: Distribution
    side: str | Choice = "full"  # the lateral extent: a side (or a choice of sides) ...
    e_m: tuple[Distribution, Distribution] | None = None  # ... or a band [e_from, e_to]

    @property
    def lateral(self) -> bool:
        return self.side != "full" or self.e_m is not None

    def to_json(self) -> dict[str, Any]:
        d = {"axle": self.axle, "start_m": self.start_m.to_json(),
             "length_m": self.length_m.to_json(), "mu": self.mu.to_json()}
        if self.side != "full":
            d["side"] = self.side if isinstance(self.side, str) else self.side.to_json()
        if self.e_m is not None:
            d["e_m"] = [self.e_m[0].to_json(), self.e_m[1].to_json()]
        return d


@dataclass(frozen=True)
class Campaign:
    """A validated campaign spec (:mod:`drifteval.campaign.spec`); ``source`` is the file it came
    from and ``text`` the TOML as given."""

    name: str
    seed: int
    kind: str
    scenario_options: tuple[tuple[str, float], ...]  # sorted (key, value) pairs of [scenario]
    sets: int
    patches: tuple[PatchSpec, ...]
    controllers: tuple[str, ...]  # the arm names of [grid].controller, in grid order
    v_ref_mps: tuple[float, ...]
    controller_options: tuple[tuple[str, tuple[tuple[str, Any], ...]], ...]  # [controller.X]
    trace_every: int = 5
    description: str = ""
    # [other] (S3): sorted (OtherVehicle field, Distribution or tuple of grid values) pairs
    other: tuple[tuple[str, Any], ...] = ()
    arms: tuple[Arm, ...] = ()  # one per name in ``controllers``, same order
    arm_tables: tuple[str, ...] = ()  # the names defined in [arms] (for to_dict)
    vehicle_preset: str = vehicle_params.DEFAULT_PRESET
    # [vehicle]: sorted (VehicleParams field, Distribution or tuple of grid values) pairs
    vehicle: tuple[tuple[str, Any], ...] = ()
    # [belief]: sorted (VehicleParams field, (op, Distribution or tuple of grid values)) pairs,
    # op one of drifteval.vehicle.belief.OPS
    belief: tuple[tuple[str, tuple[str, Any]], ...] = ()
    # [loop]: sorted ("latency_s" | "noise.<channel>" | "bias.<channel>", Distribution or tuple
    # of grid values) pairs, and the per-step jitter distribution
    loop: tuple[tuple[str, Any], ...] = ()
    loop_jitter: Distribution | None = None
    base_mu: Distribution | None = None  # [scenario] base_mu; None: the scenario's default
    baseline: str | None = None  # [report] baseline as given
    run_timeout_s: float | None = None  # [campaign] run_timeout_s; None: derived by the pool
    sensitivity: Sensitivity | None = None  # [sensitivity]: sets are its design points
    road: Any = None  # [road]: a drifteval.scenario.road.Road; None: the paper's road
    failure: Failure = Failure()  # [failure]
    search: Search | None = None  # [search]: the sets are its points (sets 0 as parsed)
    estimate: EstimateSpec | None = None  # [estimate]: the sets are its stages' draws
    # [[fixed_sets]]: set i is given, not drawn: its sorted (parameter name, value) pairs, the
    # names of random_parameters() and LOOP_SEED
    fixed_sets: tuple[tuple[tuple[str, float | str], ...], ...] = ()
    # the sets of a search or an estimate, as the engine chose them (with_points); never parsed,
    # not part of the spec (to_dict, spec_hash)
    points: tuple = dataclasses.field(default=(), compare=False)
    # the file [road] knots_file named, as a path from where the spec was read (None: no file,
    # or a results folder's spec, whose road is its manifest's); for messages, not the road
    road_file: str | None = dataclasses.field(default=None, compare=False)
    source: str = dataclasses.field(default="<spec>", compare=False)
    text: str = dataclasses.field(default="", compare=False, repr=False)

    @property
    def arm_names(self) -> tuple[str, ...]:
        return self.controllers

    def arm(self, name: str) -> Arm:
        return next(a for a in self.arms if a.name == name)

    @property
    def staged(self) -> bool:
        """Whether its sets are chosen while it runs ([search] or [estimate]), not parsed."""
        return self.search is not None or self.estimate is not None

    def with_points(self, points) -> Campaign:
        """This campaign with the sets ``points`` (a search's or an estimate's, as the engine
        defines them): one set per point."""
        return dataclasses.replace(self, points=tuple(points), sets=len(points))

    def random_parameters(self) -> tuple[tuple[str, Distribution | Choice], ...]:
        """Every field drawn per set from a distribution (a ``Uniform``, a ``Normal`` or a
        patch side's ``Choice``; not a constant, a grid axis, a patch's band, or the per-step
        jitter), named as a [sensitivity] parameter is, in this order:
        ``ice.patches[<j>].start_m``, ``.length_m``, ``.mu``, ``.side`` for each patch ``j`` in
        turn, ``scenario.base_mu``, then ``vehicle.<field>``, ``other.<field>``,
        ``loop.latency_s``, ``loop.noise.<channel>``, ``loop.bias.<channel>``, each group
        sorted by name."""
        out = [(f"ice.patches[{j}].{field}", getattr(p, field))
               for j, p in enumerate(self.patches)
               for field in ("start_m", "length_m", "mu", "side")]
        out.append(("scenario.base_mu", self.base_mu))
        out += [(f"vehicle.{k}", v) for k, v in self.vehicle]
        out += [(f"other.{k}", v) for k, v in self.other]
        loop = dict(self.loop)
        out.append(("loop.latency_s", loop.get("latency_s")))
        for what in ("noise", "bias"):
            out += [(f"loop.{k}", v) for k, v in self.loop if k.startswith(f"{what}.")]
        return tuple((name, d) for name, d in out if isinstance(d, (Uniform, Normal, Choice)))

    @property
    def baseline_arm(self) -> str:
        return resolve_baseline(self.baseline, self.controllers)

    def scenario_kwargs(self, **changes: Any) -> dict[str, Any]:
        """The keyword arguments of ``make_scenario(kind, v, ...)`` for this campaign's runs:
        the [scenario] options, the [road] and, with [other] in a kind without its own
        oncoming car, a default one (its fields drawn per set); ``changes`` on top."""
        out = dict(self.scenario_options)
        if self.road is not None:
            out["road"] = self.road
        if self.other and self.kind != "s3":
            out["other"] = {}
        out.update(changes)
        return out

    def options_for(self, arm: str) -> dict[str, Any]:
        """The options an arm's controller gets: ``[controller.C]`` for its controller ``C``,
        updated with the arm's own."""
        a = self.arm(arm) if self.arms else Arm(arm, arm)
        return {**dict(dict(self.controller_options).get(a.controller, ())), **dict(a.options)}

    @property
    def n_runs(self) -> int:
        """The runs of the spec: every set at every speed, grid point and arm; with a search's
        or an estimate's points, each point's runs (one speed and grid point, its arms)."""
        if self.points:
            return sum(len(point["arms"]) for point in self.points)
        return (self.sets * len(self.other_grid) * len(self.vehicle_grid) * len(self.loop_grid)
                * len(self.belief_grid) * len(self.controllers) * len(self.v_ref_mps))

    @property
    def other_grid(self) -> list[dict[str, float]]:
        """Every combination of the [other] grid axes (lists), in spec order; ``[{}]`` if none."""
        return _grid(self.other)

    @property
    def vehicle_grid(self) -> list[dict[str, float]]:
        """Every combination of the [vehicle] grid axes (lists); ``[{}]`` if none."""
        return _grid(self.vehicle)

    @property
    def loop_grid(self) -> list[dict[str, float]]:
        """Every combination of the [loop] grid axes (lists); ``[{}]`` if none."""
        return _grid(self.loop)

    @property
    def belief_grid(self) -> list[dict[str, float]]:
        """Every combination of the [belief] grid axes, ``{field: value}`` (the op's number);
        ``[{}]`` if none. Like the [loop] axes, each is a condition with its own table rows."""
        return _grid(tuple((k, entry) for k, (_, entry) in self.belief))

    def belief_of(self, arm: str) -> tuple[tuple[str, tuple[str, Any]], ...]:
        """The beliefs of ``arm``: its own, else the campaign's [belief]."""
        own = self.arm(arm).belief if self.arms else None
        return self.belief if own is None else own

    @property
    def has_belief(self) -> bool:
        """Whether some arm's controller may be built with another car than the true one."""
        screened = self.sensitivity is not None and any(
            n.startswith("belief.") for n, _, _ in self.sensitivity.parameters)
        return bool(self.belief) or any(a.belief for a in self.arms) or screened

    @property
    def belief_fields(self) -> tuple[str, ...]:
        """The car's fields some arm believes otherwise (the row's ``belief_<field>`` columns):
        those a belief names, ``a`` and ``b`` both if it names either (one moves the other)."""
        names = {k for k, _ in self.belief} | {k for a in self.arms for k, _ in a.belief or ()}
        if self.sensitivity is not None:
            names |= {n.partition(".")[2] for n, _, _ in self.sensitivity.parameters
                      if n.startswith("belief.")}
        if names & {"a", "b"}:
            names |= {"a", "b"}
        return tuple(sorted(names))

    @property
    def has_loop(self) -> bool:
        """Whether its runs have a [loop] (given, or screened by [sensitivity])."""
        screened = self.sensitivity is not None and any(
            n.startswith("loop.") for n, _, _ in self.sensitivity.parameters)
        return bool(self.loop) or self.loop_jitter is not None or screened

    @property
    def vehicle_fields(self) -> tuple[str, ...]:
        """The car's fields this campaign sets (the row's ``vehicle_<field>`` columns)."""
        return tuple(name for name, _ in self.vehicle)

    def to_dict(self) -> dict[str, Any]:
        """The normalised spec as TOML-shaped JSON; equal dicts mean equal campaigns. Sections
        a spec does not use are left out, so adding a section type changes no existing hash."""
        scenario = {"kind": self.kind, **dict(self.scenario_options)}
        if self.base_mu is not None:
            scenario["base_mu"] = self.base_mu.to_json()
        d = {
            "campaign": {"name": self.name, "seed": self.seed, "trace_every": self.trace_every,
                         "description": self.description},
            "scenario": scenario,
            "ice": {
                "sets": 0 if self.staged else self.sets,  # not the engine's points
                "patches": [p.to_json() for p in self.patches],
            },
            "grid": {"controller": list(self.controllers), "v_ref_mps": list(self.v_ref_mps)},
            "controller": {name: dict(opts) for name, opts in self.controller_options},
        }
        if self.run_timeout_s is not None:
            d["campaign"]["run_timeout_s"] = self.run_timeout_s
        if self.road is not None:  # only then, so the hash of a campaign without [road] stays
            d["road"] = self.road.to_dict()
        if self.other:  # only then, so the hash of a campaign without [other] is unchanged
            d["other"] = _section_json(self.other)
        if self.vehicle or self.vehicle_preset != vehicle_params.DEFAULT_PRESET:
            d["vehicle"] = {"preset": self.vehicle_preset, **_section_json(self.vehicle)}
        if self.belief:  # only then, so the hash of a campaign without [belief] stays
            d["belief"] = _belief_json(self.belief)
        if self.has_loop:
            d["loop"] = _section_json(self.loop)
            if self.loop_jitter is not None:
                d["loop"]["jitter_s"] = self.loop_jitter.to_json()
        if self.arm_tables:
            d["arms"] = {a.name: {"controller": a.controller, "options": dict(a.options),
                                  "description": a.description,
                                  **({} if a.belief is None else
                                     {"belief": _belief_json(a.belief)})}
                         for a in self.arms if a.name in self.arm_tables}
        if self.baseline is not None:
            d["report"] = {"baseline": self.baseline}
        if self.sensitivity is not None:
            d["sensitivity"] = self.sensitivity.to_json()
        if self.failure != Failure():  # the default is every older spec's: its hash stays
            d["failure"] = self.failure.to_json()
        if self.search is not None:
            d["search"] = self.search.to_json()
        if self.estimate is not None:
            d["estimate"] = self.estimate.to_json()
        if self.fixed_sets:
            d["fixed_sets"] = [dict(s) for s in self.fixed_sets]
        return d

    def spec_hash(self) -> str:
        from drifteval.campaign.hashing import canonical_hash

        return canonical_hash(self.to_dict())


DEFAULT_BASELINE = "esc"


def resolve_baseline(given: str | None, arms: tuple[str, ...] | list[str]) -> str:
    """The arm the others are compared with: ``[report] baseline`` if given, else
    :data:`DEFAULT_BASELINE` if it is an arm, else the last arm of the grid."""
    if given:
        return given
    return DEFAULT_BASELINE if DEFAULT_BASELINE in arms else arms[-1]


def _grid(section: tuple[tuple[str, Any], ...]) -> list[dict[str, float]]:
    axes = [(k, v) for k, v in section if isinstance(v, tuple)]
    return [dict(zip([k for k, _ in axes], combo))
            for combo in itertools.product(*[v for _, v in axes])]


def axis_ends(entry: Any) -> tuple:
    """The values an Axis entry (a grid's tuple or a distribution) reaches at its ends: the
    grid's values, the distribution's support's ends."""
    return tuple(entry) if isinstance(entry, tuple) else (entry.low, entry.high)


def entry_json(entry: Any) -> Any:
    """An Axis entry as a spec writes it: a grid as a list, a distribution as its JSON."""
    return list(entry) if isinstance(entry, tuple) else entry.to_json()


def _section_json(section: tuple[tuple[str, Any], ...]) -> dict[str, Any]:
    return {k: entry_json(v) for k, v in section}


def _belief_json(belief: tuple[tuple[str, tuple[str, Any]], ...]) -> dict[str, Any]:
    return {field: {op: entry_json(e)} for field, (op, e) in belief}



def loop_jitter(dist: Distribution) -> loop_config.Jitter:
    """The scenario's :class:`~drifteval.scenario.loop.Jitter` of a spec distribution."""
    if isinstance(dist, Uniform):
        return loop_config.Jitter("uniform", dist.low, dist.high)
    return loop_config.Jitter("normal", dist.mean, dist.sd, dist.low, dist.high)
