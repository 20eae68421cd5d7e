"""The shape of a campaign spec as pydantic models, and the one translator of their errors.

Every table is a model that refuses unknown keys; numbers are strict (a string or a boolean is
no number) and finite, with their bounds as field constraints. A value that may vary takes one of
the value forms, told apart by a discriminator on the value's type and keys:

- a number: a constant (:class:`~.types.Constant`);
- ``{ uniform = [low, high] }``: drawn uniformly per set (:class:`~.types.Uniform`);
- ``{ normal = [mean, sd], clip = [low, high] }``, ``clip`` optional: a normal draw, clipped
  (:class:`~.types.Normal`);
- a list of numbers: a grid axis, in [other], [vehicle] and [loop] only (a tuple);
- for a patch's ``side`` a side or ``{ choice = [side, ...] }`` (:class:`~.types.Choice`);
- for a controller option a number, a boolean or a string, kept as written.

Validators turn each form into its :mod:`.types` value and check what its support may reach
(a field's range over every draw). What joins sections (arms and their controllers, the
scenario a campaign builds, [sensitivity] names) is :mod:`.checks`' part.

:func:`validate` refuses a spec with the :class:`~.types.SpecError` of pydantic's first
error, worded by :func:`translate`: the key from the error's location
(:func:`~.types.spec_key`), the words from its type and the constraints of the field it
names, e.g. ``[ice].sets: must be an integer in [1, 1000000], got '100'``.
"""

import dataclasses
import math
from typing import Annotated, Any, Literal, Union, get_args, get_origin

import annotated_types
from pydantic import (AfterValidator, BaseModel, ConfigDict, Discriminator, Field, Tag,
                      ValidationError, ValidationInfo, create_model, field_validator,
                      model_validator)
from pydantic.fields import FieldInfo
from pydantic_core import PydanticCustomError
from typing_extensions import TypeAliasType

from drifteval.campaign.spec.types import (DISTRIBUTION_FORMS, ESTIMATE_METHODS, FAILURE_EVENTS,
                                           MAX_ESTIMATE_RUNS, MAX_RUN_TIMEOUT_S,
                                           MAX_SEARCH_RUNS, MAX_SETS, MAX_TIME_S, MIN_STAGE_RUNS,
                                           NAME_PATTERN, SEARCH_METHODS, SENSITIVITY_METHODS,
                                           TABLES, Choice, Constant, Normal, SpecError, Uniform,
                                           axis_ends, loop_jitter, show, spec_key)
from drifteval.scenario import friction, scenarios
from drifteval.scenario import loop as loop_config
from drifteval.sim import metrics
from drifteval.vehicle import params as vehicle_params

TAG = "form:"  # the value forms' tags: a location part that names a form, not a key
AXIS_FORMS = ("a number, { uniform = [low, high] }, { normal = [mean, sd], clip = [low, high] } "
              "or a list of numbers (a grid axis)")
SIDE_FORMS = f"one of {', '.join(friction.SIDES)} or {{ choice = [...] }} of them"
OPTION_FORMS = "a number, a boolean or a string"
BELIEF_FORMS = ("one of { relative = F }, { add = D } or { value = V } (F a factor on the true "
                "value, D added to it, V the value; each a number, a grid axis or a "
                "distribution)")


class Unit(str):
    """A field's unit (with its leading space), for the words of its bounds."""


def refuse(message: str) -> PydanticCustomError:
    """What a validator raises: ``message`` is the whole explanation, "got" and all."""
    return PydanticCustomError("spec", "{message}", {"message": message})


class Table(BaseModel):
    model_config = ConfigDict(extra="forbid")


Number = Annotated[float, Field(strict=True, allow_inf_nan=False)]
Text = Annotated[str, Field(strict=True)]


def integer(low: int, high: int | None = None) -> Any:
    return Annotated[int, Field(strict=True, ge=low, le=high)]


def _distinct(values: list) -> list:
    """A list without repeats (a repeat would duplicate runs)."""
    seen = set()
    for x in values:
        if x in seen:
            raise refuse(f"must not repeat a value, got {show(x)} twice in {show(values)}")
        seen.add(x)
    return values


Pair = Annotated[list[Number], Field(min_length=2, max_length=2)]


# -- value forms ------------------------------------------------------------------------------


class _Uniform(Table):
    uniform: Pair

    @model_validator(mode="after")
    def _ordered(self):
        if self.uniform[0] > self.uniform[1]:
            raise refuse("uniform needs [low, high] with low <= high, got "
                         f"{show(self.model_dump())}")
        return self


class _Normal(Table):
    normal: Pair
    clip: Pair = None

    @model_validator(mode="after")
    def _spread(self):
        shown = show(self.model_dump(exclude_none=True))
        if self.normal[1] < 0.0:
            raise refuse(f"normal needs [mean, sd] with sd >= 0, got {shown}")
        if self.clip is not None and self.clip[0] > self.clip[1]:
            raise refuse(f"clip needs [low, high] with low <= high, got {shown}")
        return self


class _Choice(Table):
    choice: Annotated[list[Literal[friction.SIDES]], Field(min_length=1)]


GridAxis = Annotated[list[Number], Field(min_length=1, description="a non-empty list of numbers "
                                                                   "(a grid axis)"),
                     AfterValidator(_distinct)]


def _form_of(value: Any) -> str | None:
    """The tag of the form ``value`` is written in (None: no form at all)."""
    if isinstance(value, bool):
        return TAG + "bool"
    if isinstance(value, (int, float)):
        return TAG + "number"
    if isinstance(value, str):
        return TAG + "text"
    if isinstance(value, list):
        return TAG + "axis"
    if isinstance(value, dict):
        kinds = [k for k in ("uniform", "normal", "choice") if k in value]
        return TAG + kinds[0] if len(kinds) == 1 else None
    return None


def _value(form: Any) -> Any:
    """The spec value of a validated form."""
    if isinstance(form, float):
        return Constant(form)
    if isinstance(form, list):
        return tuple(form)
    if isinstance(form, _Uniform):
        return Uniform(*form.uniform)
    if isinstance(form, _Normal):
        return Normal(*form.normal, *(form.clip or (-math.inf, math.inf)))
    if isinstance(form, _Choice):
        return Choice(tuple(form.choice))
    return form


def _forms(name: str, forms: str, *, convert: bool = True, **members: Any) -> TypeAliasType:
    """A tagged union of value forms (``members``: tag -> type); ``forms`` words them for a value
    of none of them. A named alias: pydantic builds its schema once per model, not per field."""
    union = Union[tuple(Annotated[tp, Tag(TAG + tag)] for tag, tp in members.items())]
    tell = Discriminator(_form_of, custom_error_type="value_form",
                         custom_error_message=f"must be {forms}",
                         custom_error_context={"forms": forms})
    if not convert:
        return TypeAliasType(name, Annotated[union, tell])
    return TypeAliasType(name, Annotated[union, tell, AfterValidator(_value)])


Distribution = _forms("Distribution", DISTRIBUTION_FORMS, number=Number, uniform=_Uniform,
                      normal=_Normal)
Axis = _forms("Axis", AXIS_FORMS, number=Number, uniform=_Uniform, normal=_Normal, axis=GridAxis)
Side = _forms("Side", SIDE_FORMS, text=Literal[friction.SIDES], choice=_Choice)
OptionValue = _forms("OptionValue", OPTION_FORMS, convert=False, bool=Any, number=Any, text=Any)
Options = dict[str, OptionValue]


def within(low: float, high: float = math.inf, *, low_open: bool = False, unit: str = ""):
    """A validator: the whole support of a distribution lies in ``[low, high]``
    (``(low, high]`` when ``low_open``)."""

    def check(dist):
        ok_low = dist.low > low if low_open else dist.low >= low
        if not (ok_low and dist.high <= high):
            left = "(" if low_open else "["
            rng = f"> {low:g}{unit}" if math.isinf(high) else f"in {left}{low:g}, {high:g}]{unit}"
            what = "" if isinstance(dist, Constant) else " over its whole support"
            raise refuse(f"must be {rng}{what}, got {show(dist.to_json())}")
        return dist

    return AfterValidator(check)


Mu = Annotated[Distribution, within(0.0, friction.MAX_MU, low_open=True)]


# -- sections ---------------------------------------------------------------------------------


class _Campaign(Table):
    name: Annotated[str, Field(strict=True, max_length=100, pattern=f"^{NAME_PATTERN.pattern}$",
                               description="a folder name of letters, digits, '.', '_' and '-' "
                                           "(at most 100, not starting with '.', '_' or '-')")]
    seed: integer(0, 2**63 - 1)
    description: Text = ""
    trace_every: integer(0, 1_000_000) = 5
    run_timeout_s: Annotated[Number, Field(gt=0.0, le=MAX_RUN_TIMEOUT_S), Unit(" s")] = None


class _Scenario(Table):
    """make_scenario's options a spec may set (the rest of a Scenario comes from the run)."""

    kind: Literal[scenarios.KINDS]
    distance_m: Number = None
    abort_lat_err_m: Number = None
    control_period_s: Number = None
    base_mu: Mu = None
    e_ref_m: Number = None
    s0_m: Number = None
    v0_mps: Number = None
    max_time_s: Annotated[Number, Field(gt=0.0, le=MAX_TIME_S), Unit(" s of simulated time")] = None
    ego_lane: integer(1) = None


def _band(band: list) -> tuple:
    if not band[0].high < band[1].low:
        raise refuse("must have e_from < e_to for every draw, got "
                     f"{show([d.to_json() for d in band])}")
    return tuple(band)


class _Patch(Table):
    axle: Literal[friction.AXLES]
    start_m: Distribution
    length_m: Annotated[Distribution, within(0.0, low_open=True, unit=" m")]
    mu: Mu = None  # None: [ice].mu
    side: Side = "full"
    e_m: Annotated[list[Distribution], Field(min_length=2, max_length=2,
                                             description="a band [e_from, e_to] in m (e > 0 to "
                                                         "the left)"),
                   AfterValidator(_band)] = None

    @model_validator(mode="after")
    def _one_lateral_extent(self):
        if "side" in self.model_fields_set and self.e_m is not None:
            raise refuse("takes side or e_m, not both")
        return self


class _Ice(Table):
    sets: integer(1, MAX_SETS) = 1
    mu: Mu = Constant(friction.ICE_MU)
    patches: Annotated[list[_Patch], Field(
        max_length=friction.MAX_PATCHES,
        description=f"a list of tables with keys {', '.join(_Patch.model_fields)}")] = []


class _Grid(Table):
    controller: Annotated[list[Text], Field(min_length=1, description="a non-empty list of arm "
                                                                      "or controller names"),
                          AfterValidator(_distinct)]
    v_ref_mps: Annotated[
        list[Annotated[Number, Field(gt=0.0, le=scenarios.MAX_V_REF_MPS), Unit(" m/s")]],
        Field(min_length=1, description="a non-empty list of speeds in m/s"),
        AfterValidator(_distinct)]


def _car_field(name: str):
    """A validator: every value (a distribution's whole support) of a [vehicle] field is inside
    the field's range."""

    def check(entry):
        for end in axis_ends(entry):
            try:
                vehicle_params.check_field(name, end)
            except vehicle_params.VehicleParamError as err:
                what = "every value" if isinstance(entry, tuple) else "the whole support"
                shown = show(entry if isinstance(entry, tuple) else entry.to_json())
                raise refuse(f"{what} must be {vehicle_params.bounds_text(name)} ({err}); "
                             f"got {shown}") from None
        return entry

    return AfterValidator(check)


_Vehicle = create_model(
    "_Vehicle", __base__=Table,
    preset=(Literal[tuple(vehicle_params.PRESETS)], vehicle_params.DEFAULT_PRESET),
    **{name: (Annotated[Axis, _car_field(name)], None) for name in vehicle_params.FIELDS})



class _Change(Table):
    """One field's belief: exactly one of ``relative`` (a factor on the true value), ``add``
    (added to it) and ``value`` (the believed value itself), each a number, a grid axis or a
    distribution per set (drifteval.vehicle.belief)."""

    relative: Axis = None
    add: Axis = None
    value: Axis = None

    @model_validator(mode="before")
    @classmethod
    def _one(cls, data):
        if not (isinstance(data, dict) and len(data) == 1):
            raise refuse(f"must be {BELIEF_FORMS}, got {show(data)}")
        return data

    @model_validator(mode="after")
    def _positive(self):
        op = self.op
        entry = getattr(self, op)
        if op == "relative" and not all(end > 0.0 for end in axis_ends(entry)):
            what = "every value" if isinstance(entry, tuple) else "the whole support"
            shown = show(entry if isinstance(entry, tuple) else entry.to_json())
            raise refuse(f"a relative factor must be > 0 over {what}, got {{ relative = "
                         f"{shown} }}")
        return self

    @property
    def op(self) -> str:
        return next(iter(self.model_fields_set))

    @property
    def entry(self):
        return getattr(self, self.op)


_Belief = create_model("_Belief", __base__=Table,
                       **{name: (_Change, None) for name in vehicle_params.FIELDS})


# any kind: S3's own oncoming car, or traffic on S1's and S2's road
_Other = create_model("_Other", __base__=Table,
                      **{f.name: (Axis, None) for f in dataclasses.fields(scenarios.OtherVehicle)})


def _loop_check(key: str, check, *args, **kwargs) -> None:
    """A check of :mod:`drifteval.scenario.loop` (its messages start with ``key``)."""
    try:
        check(key, *args, **kwargs)
    except loop_config.LoopError as err:
        raise refuse(str(err).removeprefix(f"{key}: ").removeprefix(f"{key} ")) from None


def _channel(what: str, name: str):
    """A validator of a [loop.noise] (standard deviation) or [loop.bias] channel."""

    def check(entry):
        key = spec_key(("loop", what, name))
        for end in axis_ends(entry):
            _loop_check(key, loop_config.check_channel, name, end, noise=what == "noise")
        return entry

    return AfterValidator(check)


def _channels(what: str) -> type[Table]:
    return create_model(f"_{what.title()}", __base__=Table,
                        **{c: (Annotated[Axis, _channel(what, c)], None)
                           for c in loop_config.CHANNELS})


def _latency(entry):
    """A given latency is a whole number of plant steps; a drawn one (rounded to the step) lies
    below the maximum."""
    key = spec_key(("loop", "latency_s"))
    if isinstance(entry, (tuple, Constant)):
        for value in entry if isinstance(entry, tuple) else (entry.value,):
            _loop_check(key, loop_config.check_latency, value)
    else:
        _loop_check(key, loop_config.check_drawn_latency, entry.low, entry.high,
                    show(entry.to_json()))
    return entry


class _Loop(Table):
    latency_s: Annotated[Axis, AfterValidator(_latency)] = None
    jitter_s: Distribution = None  # per control step, from the set's loop seed
    noise: _channels("noise") = None
    bias: _channels("bias") = None

    @field_validator("jitter_s")
    @classmethod
    def _jitter(cls, jitter, info: ValidationInfo):
        shown = show(jitter.to_json())
        if isinstance(jitter, Constant):
            raise refuse("must be a distribution per control step ({ uniform = [low, high] } or "
                         "{ normal = [mean, sd], clip = [low, high] }); a constant delay is "
                         f"latency_s, got {shown}")
        latency = info.data.get("latency_s")  # its highest value as a run gets it
        highest = (0.0 if latency is None else max(latency) if isinstance(latency, tuple) else
                   latency.value if isinstance(latency, Constant) else
                   loop_config.round_latency(latency.high))
        _loop_check(spec_key(("loop", "jitter_s")), loop_config.check_jitter,
                    loop_jitter(jitter), highest, shown)
        return jitter


class _Arm(Table):
    controller: Text  # a built-in name, an entry point or "package.module:factory"
    options: Options = {}
    description: Text = ""
    belief: _Belief = None  # replaces the campaign's [belief] for this arm ({}: the true car)


class _Report(Table):
    baseline: Text = None


def _increasing(pair: list) -> tuple[float, float]:
    if not pair[0] < pair[1]:
        raise refuse(f"must be [low, high] with low < high, got {show(pair)}")
    return tuple(pair)


class _Sensitivity(Table):
    method: Literal[SENSITIVITY_METHODS] = "morris"
    trajectories: integer(2, 10_000) = 10
    levels: integer(2, 100) = 4
    parameters: Annotated[
        dict[str, Annotated[Pair, Field(description="[low, high] with low < high"),
                            AfterValidator(_increasing)]],
        Field(min_length=1, description="a table naming at least one parameter: "
                                        "name = [low, high]")]


EVENT_FORMS = f"one of {', '.join(FAILURE_EVENTS)} or a non-empty list of them"


def _events(value: Any) -> tuple[str, ...]:
    """[failure] event: one event, or a list of them meaning "any of them"."""
    events = [value] if isinstance(value, str) else value
    if not (isinstance(events, list) and events
            and all(isinstance(e, str) and e in FAILURE_EVENTS for e in events)):
        raise refuse(f"must be {EVENT_FORMS}, got {show(value)}")
    return tuple(_distinct(events))


class _Failure(Table):
    event: Annotated[Any, AfterValidator(_events)] = ("departed",)
    spin_limit_deg: Annotated[Number, Field(gt=0.0, le=180.0), Unit(" deg")] = (
        metrics.SPIN_LIMIT_DEG)


Seed = integer(0, 2**63 - 1)


class _Search(Table):
    arm: Text = None  # None: the first arm of [grid].controller
    method: Literal[SEARCH_METHODS] = "tpe"
    runs: integer(1, MAX_SEARCH_RUNS)
    batch: integer(1, MAX_SEARCH_RUNS) = None  # None: 8, or runs if fewer
    seed: Seed = None  # None: [campaign].seed


class _Estimate(Table):
    arm: Text = None  # None: the first arm of [grid].controller
    arms: Annotated[list[Text], Field(min_length=1, description="a non-empty list of arm names"),
                    AfterValidator(_distinct)] = None  # None: every arm of the grid
    method: Literal[ESTIMATE_METHODS] = "ce"
    runs_per_stage: integer(MIN_STAGE_RUNS, MAX_ESTIMATE_RUNS) = None  # None: 500, or max_runs
    elite_fraction: Annotated[Number, Field(gt=0.0, le=0.5)] = 0.1
    target_rel_halfwidth: Annotated[Number, Field(gt=0.0, lt=1.0)] = 0.3
    max_runs: integer(MIN_STAGE_RUNS, MAX_ESTIMATE_RUNS) = 5000
    seed: Seed = None  # None: [campaign].seed


def _fixed_value(value: Any) -> Any:
    if isinstance(value, dict):  # TOML read a bare dotted name, vehicle.C_r = 1, as tables
        raise refuse("must be a finite number; a parameter name is a quoted key, "
                     f"\"vehicle.C_r\" = 1.0e5, got {show(value)}")
    if isinstance(value, str):  # a drawn side's value: the checks (.checks) say it is one of them
        return value
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise refuse(f"must be a finite number, got {show(value)}")
    return value


# one fixed set: parameter name -> value (the names are checked against the spec's random
# parameters by .checks)
FixedSet = dict[str, Annotated[Any, AfterValidator(_fixed_value)]]


class CampaignSpec(Table):
    """A campaign spec's tables, in the order of :data:`~.types.SECTIONS`."""

    campaign: _Campaign
    scenario: _Scenario
    ice: _Ice = None  # None: one set without patches
    grid: _Grid
    controller: dict[str, Options] = {}
    other: _Other = None
    vehicle: _Vehicle = None
    belief: _Belief = None
    loop: _Loop = None
    arms: dict[str, _Arm] = {}
    report: _Report = None
    sensitivity: _Sensitivity = None
    road: dict[str, Any] = None  # drifteval.scenario.road.road_from_table checks its keys
    failure: _Failure = None
    search: _Search = None
    estimate: _Estimate = None
    fixed_sets: Annotated[list[FixedSet], Field(
        min_length=1, max_length=MAX_SETS,
        description="a non-empty list of tables ([[fixed_sets]]), each mapping parameter names "
                    "to numbers (a drawn side to one of its sides)")] = None


def validate(data: dict, source: str) -> CampaignSpec:
    """The validated model of a spec's tables; :class:`SpecError` for the first thing wrong."""
    try:
        return CampaignSpec.model_validate(data)
    except ValidationError as err:
        key, message = translate(err.errors(include_url=False)[0], data)
        raise SpecError(source, key, message) from None


# -- the translator ---------------------------------------------------------------------------


@dataclasses.dataclass
class _Node:
    """What a model allows at a location: the type, its constraints and markers, the words for
    a value of the wrong shape (``description``) and for a value of no form (``forms``)."""

    tp: Any = None
    meta: list = dataclasses.field(default_factory=list)
    description: str | None = None
    forms: str | None = None


def _annotated(tp: Any, meta: list | None = None, description: str | None = None) -> _Node:
    """The :class:`_Node` of an annotation: its aliases and ``Annotated`` layers taken off, their
    constraints, markers and words collected."""
    node = _Node(tp, list(meta or ()), description)
    while get_origin(node.tp) is Annotated or isinstance(node.tp, TypeAliasType):
        if isinstance(node.tp, TypeAliasType):
            node.tp = node.tp.__value__
            continue
        node.tp, *extra = get_args(node.tp)
        for x in extra:
            if isinstance(x, FieldInfo):
                node.meta += x.metadata
                node.description = x.description or node.description
            else:
                node.meta.append(x)
    for x in node.meta:
        if isinstance(x, Discriminator) and x.custom_error_context:
            node.forms = x.custom_error_context["forms"]
    return node


def _node(root: type[BaseModel], loc: tuple) -> _Node:
    """The :class:`_Node` of ``loc`` (keys, list indices and form tags) under ``root``."""
    node = _Node(root)
    for part in loc:
        tp, args = node.tp, get_args(node.tp)
        if isinstance(tp, type) and issubclass(tp, BaseModel) and part in tp.model_fields:
            info = tp.model_fields[part]
            node = _annotated(info.annotation, info.metadata, info.description)
        elif get_origin(tp) is Union:
            members = [m for m in args if Tag(part) in get_args(m)[1:]]
            node = _annotated(members[0]) if members else _Node()
        elif get_origin(tp) is list and isinstance(part, int):
            node = _annotated(args[0])
        elif get_origin(tp) is tuple and isinstance(part, int) and part < len(args):
            node = _annotated(args[0] if args[-1] is Ellipsis else args[part])
        elif get_origin(tp) is dict and isinstance(part, str):
            node = _annotated(args[1])
        else:
            return _Node()
    return node


def _bounds(meta: list, integer: bool = False) -> str:
    """The range the constraints in ``meta`` allow: ``in (0, 60] m/s``, ``>= 1``, ``at most 5``."""
    low = high = None
    low_open = high_open = False
    unit = next((x for x in meta if isinstance(x, Unit)), "")
    for x in meta:
        if isinstance(x, annotated_types.Gt):
            low, low_open = x.gt, True
        elif isinstance(x, annotated_types.Ge):
            low = x.ge
        elif isinstance(x, annotated_types.Lt):
            high, high_open = x.lt, True
        elif isinstance(x, annotated_types.Le):
            high = x.le
    text = str if integer else (lambda v: f"{v:g}")
    if low is not None and high is not None:
        return (f"in {'(' if low_open else '['}{text(low)}, {text(high)}"
                f"{')' if high_open else ']'}{unit}")
    if low is not None:
        return f"{'>' if low_open else '>='} {text(low)}{unit}"
    if high is not None:
        return f"{'<' if high_open else 'at most'} {text(high)}{unit}"
    return ""


_WORDS = {"float_type": "must be a number", "finite_number": "must be a finite number",
          "string_type": "must be a string", "bool_type": "must be true or false",
          "dict_type": "must be a table", "model_type": "must be a table",
          "model_attributes_type": "must be a table", "list_type": "must be a list"}
_FORM_WORDS = {TAG + "uniform": "{ uniform = [low, high] }",
               TAG + "normal": "{ normal = [mean, sd], clip = [low, high] }"}
_BOUNDS = ("greater_than", "greater_than_equal", "less_than", "less_than_equal")


def _at(data: Any, path: tuple) -> Any:
    for part in path:
        try:
            data = data[part]
        except (KeyError, IndexError, TypeError):
            return None
    return data


def translate(error: dict, data: Any, root: type[BaseModel] = CampaignSpec,
              tables: tuple = TABLES) -> tuple[str, str]:
    """``(key, message)`` of one pydantic error of validating ``data`` with ``root``: the key
    the error's location (:func:`~.types.spec_key` with ``tables``), the message what is
    wrong and what is allowed. An error inside a table form (a distribution, a choice) is
    worded for the whole value, at the key of the field."""
    loc, kind = tuple(error["loc"]), error["type"]
    ctx, value = error.get("ctx") or {}, error.get("input")
    cut = next((i for i, p in enumerate(loc)
                if p in (TAG + "uniform", TAG + "normal", TAG + "choice")), len(loc))
    path = tuple(p for p in loc[:cut] if not (isinstance(p, str) and p.startswith(TAG)))
    key = spec_key(path, tables)
    if cut < len(loc) and kind not in ("spec", "literal_error"):
        got = f", got {show(_at(data, path))}"
        if kind in ("extra_forbidden", "missing") or loc[cut] == TAG + "choice":
            return key, f"must be {_node(root, loc[:cut]).forms}{got}"
        return key, f"must be {_FORM_WORDS[loc[cut]]} with finite numbers{got}"
    if kind == "extra_forbidden":
        allowed = ", ".join(getattr(_node(root, loc[:-1]).tp, "model_fields", ()))
        where = spec_key(path[:-1], tables) or "the file"
        if len(path) == 1 and not isinstance(value, dict):
            key = str(path[0])  # a stray top-level key, not a [table]
        return key, f"unknown key; allowed in {where}: {allowed}"
    got = f", got {show(value)}"
    if kind == "spec":
        return key, ctx["message"]
    if kind == "missing":
        return key, "is required"
    if kind == "value_form":
        return key, f"must be {ctx['forms']}{got}"
    node = _node(root, loc)
    sizes = [x for x in node.meta if isinstance(x, (annotated_types.MinLen,
                                                    annotated_types.MaxLen))]
    if kind == "too_long" and len(sizes) < 2:
        return key, f"takes at most {ctx['max_length']} items, got {ctx['actual_length']}"
    if node.description:
        return key, f"must be {node.description}{got}"
    if kind == "too_short":
        return key, f"must have at least {ctx['min_length']} items{got}"
    if kind == "literal_error":
        return key, f"must be one of {', '.join(map(str, get_args(node.tp)))}{got}"
    if node.tp is int:
        bounds = _bounds(node.meta, integer=True)
        return key, f"must be an integer{' ' + bounds if bounds else ''}{got}"
    if kind in _BOUNDS:
        return key, f"must be {_bounds(node.meta)}{got}"
    return key, _WORDS.get(kind, error["msg"]) + got
