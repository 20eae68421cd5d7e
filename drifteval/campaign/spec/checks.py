"""What a campaign spec's models cannot check field by field, and the :class:`Campaign` of a
validated spec: the checks that join its sections (arms and the controllers they name,
[report], [sensitivity] against the arms and what each parameter allows, the road), and the
scenario built at every corner of the varied ranges with the patches on its road. How the sets
are chosen is :mod:`.sets`' part; the controllers (built-in, installed or code) are
:mod:`.controllers`'.

Every refusal is :func:`~.types.fail` at a location, worded like the models' errors
(:func:`drifteval.campaign.spec.models.translate`): ``<file>: <key>: <what is allowed>``.
"""

from __future__ import annotations

import dataclasses
import itertools
import re
from contextlib import contextmanager
from contextvars import ContextVar
from pathlib import Path
from typing import Any, Iterator

from drifteval.campaign.spec.beliefs import beliefs_of, check_beliefs
from drifteval.campaign.spec.controllers import (check_controllers_of, check_option_range,
                                                 code_arms)
from drifteval.campaign.spec.sets import (check_exclusive, check_sampled, estimate_of,
                                          failure_of, fixed_sets_of, search_of, staged_section)
from drifteval.campaign.spec.types import (CHECK_ALL, MAX_SETS, MAX_TIME_S, PATCH_PARAMETER, Arm,
                                           Campaign, Constant, PatchSpec, Sensitivity, Uniform,
                                           controller_checks, fail, loop_jitter, show)
from drifteval.scenario import friction, scenarios
from drifteval.scenario import loop as loop_config
from drifteval.vehicle import params as vehicle_params


def campaign_of(spec: Any, source: str, text: str, *, load_code: bool = True) -> Campaign:
    """The :class:`Campaign` of ``spec`` (a validated
    :class:`~drifteval.campaign.spec.models.CampaignSpec`), checking what joins its sections;
    ``load_code``: see :func:`sensitivity_of`. Its scenarios and controllers are checked by
    :func:`check_campaign`."""
    road = road_of(spec.road, source)
    road_file = road_file_of(spec.road, source)
    check_exclusive(spec, source)
    ice, screening = spec.ice, spec.sensitivity is not None
    staged = spec.search is not None or spec.estimate is not None
    fixed = spec.fixed_sets or []
    given_sets = ice is not None and "sets" in ice.model_fields_set
    if given_sets and screening:
        fail(source, ("ice", "sets"), "is the number of design points of [sensitivity]: remove it")
    if given_sets and staged:
        fail(source, ("ice", "sets"), f"must not be given with [{staged_section(spec)}]: its "
             "stages decide how many sets there are; remove it")
    if given_sets and fixed and ice.sets != len(fixed):
        fail(source, ("ice", "sets"), f"must equal the number of [[fixed_sets]], {len(fixed)}, "
             f"or be left out; got {ice.sets}")
    if ice is not None and not (screening or staged or fixed or given_sets):
        fail(source, ("ice", "sets"), "is required")
    patches = tuple(PatchSpec(p.axle, p.start_m, p.length_m, ice.mu if p.mu is None else p.mu,
                              p.side, p.e_m) for p in (ice.patches if ice else ()))
    scen = spec.scenario
    options = sorted((k, getattr(scen, k)) for k in scen.model_fields_set - {"kind", "base_mu"})
    # [loop]: "latency_s", "noise.<channel>" and "bias.<channel>" entries, and the jitter
    loop = [(k, v) for k, v in _given(spec.loop) if k == "latency_s"]
    for what in ("noise", "bias"):
        loop += [(f"{what}.{k}", v) for k, v in _given(getattr(spec.loop, what, None))]
    jitter = spec.loop.jitter_s if spec.loop else None
    vehicle = spec.vehicle
    controller_options = tuple(sorted((name, tuple(sorted(opts.items())))
                                      for name, opts in spec.controller.items()))
    names = tuple(spec.grid.controller)
    belief = beliefs_of(spec.belief) or ()
    arms = arms_of(spec.arms, names, dict(controller_options), source, belief=belief)
    for name, _ in controller_options:
        if not any(a.controller == name for a in arms):
            fail(source, ("controller", name), "sets options of a controller no arm uses; "
                 f"arms' controllers: {', '.join(sorted({a.controller for a in arms}))}")
    baseline = spec.report.baseline if spec.report else None
    if baseline is not None and baseline not in names:
        fail(source, ("report", "baseline"), f"must be one of the arms {', '.join(names)}, "
             f"got {baseline!r}")
    sensitivity = sensitivity_of(spec.sensitivity, arms, len(patches), scen.kind, source,
                                 load_code=load_code)
    sets = ice.sets if ice else 1
    if sensitivity is not None:
        sets = sensitivity.n_points
        if sets > MAX_SETS:
            fail(source, ("sensitivity",), f"makes {sets} design points, more than {MAX_SETS}")
    if staged:
        sets = 0  # the engine adds the points it chose (Campaign.with_points)
    elif fixed:
        sets = len(fixed)
    campaign = Campaign(
        name=spec.campaign.name, seed=spec.campaign.seed, kind=scen.kind,
        scenario_options=tuple(options), sets=sets, patches=patches, controllers=names,
        v_ref_mps=tuple(spec.grid.v_ref_mps), controller_options=controller_options,
        trace_every=spec.campaign.trace_every, description=spec.campaign.description,
        other=_given(spec.other), arms=arms, arm_tables=tuple(sorted(spec.arms)),
        vehicle_preset=vehicle.preset if vehicle else vehicle_params.DEFAULT_PRESET,
        vehicle=_given(vehicle, skip="preset"), belief=belief, loop=tuple(sorted(loop)),
        loop_jitter=jitter,
        base_mu=scen.base_mu, baseline=baseline, run_timeout_s=spec.campaign.run_timeout_s,
        sensitivity=sensitivity, road=road, road_file=road_file, source=source, text=text,
        failure=failure_of(spec.failure, scen.kind, spec.other is not None, source),
        search=search_of(spec.search, names, spec.campaign.seed, source),
        estimate=estimate_of(spec.estimate, names, spec.campaign.seed, source))
    if staged:
        check_sampled(campaign, spec, source)
    if fixed:
        campaign = dataclasses.replace(campaign, fixed_sets=fixed_sets_of(campaign, spec, source))
    check_beliefs(campaign, source)
    return campaign


def _given(table: Any, skip: str = "") -> tuple[tuple[str, Any], ...]:
    """The sorted (key, value) pairs a spec gave in ``table`` (a model; None: none)."""
    keys = table.model_fields_set - {skip} if table is not None else ()
    return tuple(sorted((k, getattr(table, k)) for k in keys))


def check_campaign(campaign: Campaign, *, check_controllers: str | bool) -> None:
    """The scenarios of ``campaign`` build at every corner of its ranges and its arms'
    controllers from their options: with ``check_controllers`` ``"all"`` every arm's, with
    ``"installed"`` those of built-in and entry-point controllers (an import-path arm's are
    :func:`~.controllers.check_code`'s), with False none (``True``: deprecated, ``"installed"``)."""
    check_controllers = controller_checks(check_controllers)
    check_scenarios(campaign)
    if check_controllers is False:
        return
    code = set() if check_controllers == CHECK_ALL else {name for name, _ in code_arms(campaign)}
    check_controllers_of(campaign, [a for a in campaign.arms if a.name not in code])


# -- sections that join others ----------------------------------------------------------------


def road_of(raw: dict | None, source: str):
    """[road]: a :class:`~drifteval.scenario.road.Road` (None without the section), built by
    :func:`~drifteval.scenario.road.road_from_table`; a ``knots_file`` is read relative to the
    spec's folder (:func:`road_file_of`), and the road's knots are what the campaign stores (its
    manifest holds them, so the folder needs no file beside it). Inside :func:`stored_road` (a
    results folder's spec read back) a ``knots_file`` is never read: the road is the one the
    manifest stored, wherever the command runs and whatever the file now holds."""
    if raw is None:
        return None
    from drifteval.scenario import road as road_module

    stored = _STORED_ROAD.get()
    try:
        if stored is not _NOT_A_FOLDER and "knots_file" in raw:
            return _road_of_manifest(stored, source)
        return road_module.road_from_table(raw, base=_spec_folder(source))
    except road_module.RoadError as err:
        loc = tuple(int(i) if i else name for name, i in
                    re.findall(r"([^.\[\]]+)|\[(\d+)\]", err.key))  # "segments[0].length_m"
        fail(source, ("road", *loc), str(err).removeprefix(f"{err.key}: "))


def road_file_of(raw: dict | None, source: str) -> str | None:
    """The file a [road] table's ``knots_file`` names, as a path from here (None: no file, or a
    results folder's spec read back, whose road is the manifest's)."""
    given = (raw or {}).get("knots_file")
    if not isinstance(given, str) or _STORED_ROAD.get() is not _NOT_A_FOLDER:
        return None
    return str(_spec_folder(source) / given)


def _spec_folder(source: str) -> Path:
    """Where a spec's relative paths start: the folder of its file, else the current one."""
    return Path(source).parent if Path(source).suffix == ".toml" else Path(".")


def _road_of_manifest(stored: Any, source: str):
    """The road a results folder's manifest stored (a :meth:`Road.to_dict`)."""
    from drifteval.scenario import road as road_module

    if not isinstance(stored, dict):
        fail(source, ("road", "knots_file"), "the manifest stores no road for it (its 'spec' has "
             "no [road] knots): the folder is damaged; restore its manifest.json")
    try:
        return road_module.Road(**stored)
    except (TypeError, road_module.RoadError) as err:
        fail(source, ("road", "knots_file"), f"the road the manifest stores for it does not "
             f"read ({err}): the folder is damaged; restore its manifest.json")


# The road a results folder's manifest stored, while its spec is read back (:func:`stored_road`).
_NOT_A_FOLDER = object()
_STORED_ROAD: ContextVar[Any] = ContextVar("drifteval_stored_road", default=_NOT_A_FOLDER)


@contextmanager
def stored_road(road: dict | None) -> Iterator[None]:
    """Inside, a spec is a results folder's: its ``[road] knots_file`` is not read, the road
    is ``road`` (a :meth:`Road.to_dict`, what the folder's manifest stored; None: it stored
    none, which is damage): a folder stands alone."""
    token = _STORED_ROAD.set(road)
    try:
        yield
    finally:
        _STORED_ROAD.reset(token)


def arms_of(tables: dict, names: tuple[str, ...], ctrl_opts: dict, source: str, *,
            belief: tuple = ()) -> tuple[Arm, ...]:
    """One :class:`Arm` per name of the grid: an ``[arms.X]`` table or a bare controller
    (``belief``: the campaign's, which an arm without its own has)."""
    from drifteval.control.registry import ControllerError, resolve, valid_name

    for name in tables:
        if name not in names:
            fail(source, ("arms", name), f"is not in [grid].controller ({', '.join(names)}): "
                 "list it there or remove it")
    arms = []
    for name in names:
        if name in tables:
            if not valid_name(name):
                fail(source, ("arms", name), "an arm name is letters, digits, '.', '_' and '-' "
                     f"(at most 64), got {name!r}")
            table = tables[name]
            loc = ("arms", name, "controller")
            arm = Arm(name, table.controller, tuple(sorted(table.options.items())),
                      table.description, beliefs_of(table.belief))
        else:
            loc, arm = ("grid", "controller"), Arm(name, name)
        try:
            resolve(arm.controller)
        except ControllerError as err:
            fail(source, loc, str(err))
        arms.append(arm)
    seen: dict[tuple, str] = {}
    for arm in arms:
        same = (arm.controller, tuple(sorted({**dict(ctrl_opts.get(arm.controller, ())),
                                             **dict(arm.options)}.items())),
                belief if arm.belief is None else arm.belief)
        if same in seen:
            fail(source, ("grid", "controller"), f"arms {seen[same]!r} and {arm.name!r} are the "
                 f"same controller {arm.controller!r} with the same options and beliefs: they "
                 "would be the same runs")
        seen[same] = arm.name
    return tuple(arms)


def sensitivity_of(raw: Any, arms: tuple[Arm, ...], n_patches: int, kind: str, source: str, *,
                   load_code: bool = True) -> Sensitivity | None:
    """[sensitivity]: its parameter ranges (``[low, high]`` pairs, checked by the model), each
    inside what the parameter allows (a car field's bounds, an option's declaration, a
    friction's). ``load_code`` False: the range of an option of an import-path arm is taken as
    given (its declaration is code: :func:`check_code` checks it at the launch)."""
    from drifteval.control.options import OptionError
    from drifteval.control.registry import resolve

    if raw is None:
        return None
    arm_by_name = {a.name: a for a in arms}
    out = []
    for name, (lo, hi) in raw.parameters.items():
        loc = ("sensitivity", "parameters", name)
        shown = show([lo, hi])
        head, _, tail = name.partition(".")
        try:
            if head == "vehicle":
                for end in (lo, hi):
                    vehicle_params.check_field(tail, end)
            elif head == "belief":  # a relative factor on the true car's field
                if tail not in vehicle_params.FIELDS:
                    fail(source, loc, "belief.<field> must name a vehicle field; allowed: "
                         f"{', '.join(vehicle_params.FIELDS)}")
                if not lo > 0.0:
                    fail(source, loc, f"a belief is a relative factor here, > 0, got {shown}")
            elif head == "scenario" and tail == "base_mu":
                _mu_range(source, loc, lo, hi)
            elif head == "ice":
                m = PATCH_PARAMETER.fullmatch(name)
                if not m or int(m.group(1)) >= n_patches:
                    fail(source, loc, "must be ice.patches[j].start_m|length_m|mu with "
                         f"j < {n_patches}")
                if m.group(2) == "mu":
                    _mu_range(source, loc, lo, hi)
                elif lo < 0.0 or (m.group(2) == "length_m" and lo <= 0.0):
                    fail(source, loc, f"must be >= 0 m (length > 0), got {shown}")
            elif head == "loop":
                _loop_range(source, loc, tail, lo, hi, shown)
            elif head == "other":
                if kind != "s3":
                    fail(source, loc, "other.* parameters need kind s3")
                fields = [f.name for f in dataclasses.fields(scenarios.OtherVehicle)]
                if tail not in fields:
                    fail(source, loc, f"unknown oncoming-car field; allowed: {', '.join(fields)}")
            elif head in arm_by_name:
                if load_code or not resolve(arm_by_name[head].controller).is_import_path:
                    check_option_range(source, loc, arm_by_name[head], tail, lo, hi)
            else:
                fail(source, loc, "must be vehicle.<field>, belief.<field>, <arm>.<option>, "
                     "scenario.base_mu, "
                     "ice.patches[j].<field>, loop.<field> or other.<field>; arms: "
                     f"{', '.join(arm_by_name)}")
        except (vehicle_params.VehicleParamError, OptionError) as err:
            fail(source, loc, f"range {shown} leaves what is allowed: {err}")
        out.append((name, lo, hi))
    return Sensitivity(raw.method, raw.trajectories, raw.levels, tuple(out))


def _mu_range(source: str, loc: tuple, lo: float, hi: float) -> None:
    if not (lo > 0.0 and hi <= friction.MAX_MU):
        fail(source, loc, f"must be in (0, {friction.MAX_MU:g}] over its whole support, "
             f"got {show({'uniform': [lo, hi]})}")


def _loop_range(source: str, loc: tuple, tail: str, lo: float, hi: float, shown: str) -> None:
    what, _, channel = tail.partition(".")
    if tail == "latency_s":
        try:
            loop_config.check_drawn_latency(tail, lo, hi, shown)
        except loop_config.LoopError as err:
            fail(source, loc, str(err).removeprefix(f"{tail} "))
    elif what in ("noise", "bias") and channel:
        for end in (lo, hi):
            try:
                loop_config.check_channel(tail, channel, end, noise=what == "noise")
            except loop_config.LoopError as err:
                fail(source, loc, str(err).removeprefix(f"{tail}: ").removeprefix(f"{tail} "))
    else:
        fail(source, loc, "must be loop.latency_s, loop.noise.<channel> or loop.bias.<channel>; "
             f"channels: {', '.join(loop_config.CHANNELS)}")


def other_extremes(campaign: Campaign) -> list[dict[str, float]]:
    """Every corner of the [other] ranges (each field at its low or high end), so that joint
    constraints (e.g. S3's ice start and length together) are checked over the whole box."""
    return _corners(campaign.other)


def _corners(section: tuple[tuple[str, Any], ...]) -> list[dict[str, float]]:
    ends = [(k, sorted({min(x), max(x)}) if isinstance(x, tuple) else sorted({x.low, x.high}))
            for k, x in section]
    if not ends:
        return [{}]
    return [dict(zip([k for k, _ in ends], combo))
            for combo in itertools.product(*[e for _, e in ends])]


# -- the scenarios of a campaign --------------------------------------------------------------


def check_scenarios(campaign: Campaign) -> None:
    """Build scenarios at every corner of the varied ranges: what Scenario rejects (e.g.
    ``s0_m + distance_m`` beyond the road, S3's ice off the road for some start and length, a
    car whose body is shorter than its wheelbase) becomes a spec error here, not a failed run."""
    from drifteval.scenario.scenarios import ScenarioError

    source = campaign.source
    base = vehicle_params.preset(campaign.vehicle_preset)
    mus = (None,) if campaign.base_mu is None else (campaign.base_mu.low, campaign.base_mu.high)
    for speed in campaign.v_ref_mps:
        for mu in mus:
            extra = {} if mu is None else {"base_mu": mu}
            try:
                scen = scenarios.make_scenario(campaign.kind, speed, patches=(),
                                               **campaign.scenario_kwargs(**extra))
            except ScenarioError as err:
                text = str(err)
                prefix = f"scenario {err.field} "
                text = text.removeprefix(prefix if text.startswith(prefix) else "scenario ")
                fail(source, ("scenario", *err.field.split(".")), text)
        if scen.max_time_s is None and scen.time_limit_s > MAX_TIME_S:
            fail(source, ("scenario", "max_time_s"), f"is not given, so a run at v_ref_mps = "
                 f"{speed:g} would last up to max(60 s, 4 distance_m / v_ref_mps) = "
                 f"{scen.time_limit_s:g} s, more than a run may ({MAX_TIME_S:g} s of simulated "
                 f"time): give max_time_s <= {MAX_TIME_S:g}")
        _check_loop_delay(campaign, scen)
        for other in other_extremes(campaign) if campaign.other else ():
            try:
                scenarios.make_scenario(campaign.kind, speed, patches=(),
                                        **campaign.scenario_kwargs(other=other))
            except ScenarioError as err:
                loc = tuple(err.field.split(".")) if "." in err.field else ("other",)
                fail(source, loc, f"{err} (with {show(other)})")
    for corner in _corners(campaign.vehicle):
        try:
            base.replace(**corner).validate()
        except vehicle_params.VehicleParamError as err:
            fail(source, ("vehicle", err.field), f"{err} (with {show(corner)})")
    _check_patches(campaign, scen.road)


def _check_loop_delay(campaign: Campaign, scen) -> None:
    """The longest delay of a command (the highest latency a run gets, rounded to the plant
    step, plus the jitter's) is shorter than the run ``scen``, as every run's Scenario
    requires."""
    latency = dict(campaign.loop).get("latency_s")
    design = {n: hi for n, _, hi in (campaign.sensitivity.parameters
                                     if campaign.sensitivity else ())}
    highest = (0.0 if latency is None else max(latency) if isinstance(latency, tuple) else
               latency.value if isinstance(latency, Constant) else
               loop_config.round_latency(latency.high))
    if "loop.latency_s" in design:
        highest = max(highest, loop_config.round_latency(design["loop.latency_s"]))
    jitter = 0.0 if campaign.loop_jitter is None else loop_jitter(campaign.loop_jitter).support[1]
    if highest + jitter < scen.time_limit_s:
        return
    key = ("sensitivity", "parameters", "loop.latency_s") if "loop.latency_s" in design else (
        ("loop", "latency_s") if latency is not None else ("loop", "jitter_s"))
    fail(campaign.source, key, f"can delay a command by {highest + jitter:g} s, not shorter "
         f"than the run's time limit {scen.time_limit_s:g} s at v_ref_mps = "
         f"{scen.v_ref_mps:g} ([scenario] max_time_s): a command must act before the run ends")


def _check_patches(campaign: Campaign, road) -> None:
    """Every draw of every patch (a [sensitivity] range in place of the patch's own) lies on
    ``road``."""
    source = campaign.source
    design = {n: (lo, hi) for n, lo, hi in (campaign.sensitivity.parameters
                                            if campaign.sensitivity else ())}
    for j, p in enumerate(campaign.patches):
        loc = ("ice", "patches", j)
        for field in ("start_m", "length_m"):
            if f"ice.patches[{j}].{field}" in design:
                p = dataclasses.replace(p, **{field: Uniform(*design[f"ice.patches[{j}].{field}"])})
        if p.start_m.low < 0.0:
            fail(source, (*loc, "start_m"), f"must be >= 0 m (the road runs from 0 to "
                 f"{road.length_m:g} m), got {show(p.start_m.to_json())}")
        end = p.start_m.high + p.length_m.high
        if end > road.length_m:
            fail(source, loc, f"can end at s = {end:g} m, beyond the road (s from 0 to "
                 f"{road.length_m:g} m): start_m + length_m must be <= {road.length_m:g}")
        if p.e_m is not None and not (road.right_edge_m <= p.e_m[0].low
                                      and p.e_m[1].high <= road.left_edge_m):
            fail(source, (*loc, "e_m"), f"can reach e = {p.e_m[0].low:g} .. "
                 f"{p.e_m[1].high:g} m, beyond the road (its edges are e = "
                 f"{road.right_edge_m:g} and {road.left_edge_m:g} m)")
