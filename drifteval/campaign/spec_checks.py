"""What a campaign spec's models cannot check field by field: the checks that join its sections
(arms and the controllers they name, [report] and [sensitivity] against the arms, the scenario
built at every corner of the varied ranges, the patches on its road), the :class:`Campaign` of a
validated spec, and the checks of import-path controllers a launch makes.

Every refusal is :func:`~.spec_types.fail` at a location, worded like the models' errors
(:func:`drifteval.campaign.spec_models.translate`): ``<file>: <key>: <what is allowed>``.
"""

from __future__ import annotations

import dataclasses
import itertools
import re
from contextlib import contextmanager
from contextvars import ContextVar
from pathlib import Path
from typing import Any, Iterator

from drifteval.campaign.spec_types import (MAX_SETS, PATCH_PARAMETER, Arm, Campaign, PatchSpec,
                                           Sensitivity, SpecError, Uniform, fail, show)
from drifteval.scenario import friction, scenarios
from drifteval.scenario import loop as loop_config
from drifteval.vehicle import params as vehicle_params


def campaign_of(spec: Any, source: str, text: str, *, load_code: bool = True) -> Campaign:
    """The :class:`Campaign` of ``spec`` (a validated
    :class:`~drifteval.campaign.spec_models.CampaignSpec`), checking what joins its sections;
    ``load_code``: see :func:`sensitivity_of`. Its scenarios and controllers are checked by
    :func:`check_campaign`."""
    road = road_of(spec.road, source)
    ice, screening = spec.ice, spec.sensitivity is not None
    if ice is not None and screening and "sets" in ice.model_fields_set:
        fail(source, ("ice", "sets"), "is the number of design points of [sensitivity]: remove it")
    if ice is not None and not screening and "sets" not in ice.model_fields_set:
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
    arms = arms_of(spec.arms, names, dict(controller_options), source)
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
    return Campaign(
        name=spec.campaign.name, seed=spec.campaign.seed, kind=scen.kind,
        scenario_options=tuple(options), sets=sets, patches=patches, controllers=names,
        v_ref_mps=tuple(spec.grid.v_ref_mps), controller_options=controller_options,
        trace_every=spec.campaign.trace_every, description=spec.campaign.description,
        other=_given(spec.other), arms=arms, arm_tables=tuple(sorted(spec.arms)),
        vehicle_preset=vehicle.preset if vehicle else vehicle_params.DEFAULT_PRESET,
        vehicle=_given(vehicle, skip="preset"), loop=tuple(sorted(loop)), loop_jitter=jitter,
        base_mu=scen.base_mu, baseline=baseline, run_timeout_s=spec.campaign.run_timeout_s,
        sensitivity=sensitivity, road=road, source=source, text=text)


def _given(table: Any, skip: str = "") -> tuple[tuple[str, Any], ...]:
    """The sorted (key, value) pairs a spec gave in ``table`` (a model; None: none)."""
    keys = table.model_fields_set - {skip} if table is not None else ()
    return tuple(sorted((k, getattr(table, k)) for k in keys))


def check_campaign(campaign: Campaign, *, check_controllers: bool, load_code: bool) -> None:
    """The scenarios of ``campaign`` build at every corner of its ranges and, with
    ``check_controllers``, its arms' controllers from their options (an import-path arm's only
    with ``load_code``)."""
    check_scenarios(campaign)
    if check_controllers:
        code = {name for name, _ in code_arms(campaign)}
        check_controllers_of(campaign, [a for a in campaign.arms
                                        if load_code or a.name not in code])


# -- sections that join others ----------------------------------------------------------------


def road_of(raw: dict | None, source: str):
    """[road]: a :class:`~drifteval.scenario.road.Road` (None without the section), built by
    :func:`~drifteval.scenario.road.road_from_table`; a ``knots_file`` is read relative to the
    spec's folder, and the road's knots are what the campaign stores (its manifest holds them,
    so the folder needs no file beside it)."""
    if raw is None:
        return None
    from drifteval.scenario import road as road_module

    given = raw.get("knots_file")
    base = Path(source).parent if Path(source).suffix == ".toml" else Path(".")
    if isinstance(given, str) and _ROAD_FALLBACK.get() is not None and not (base / given).exists():
        return road_module.Road(**_ROAD_FALLBACK.get())  # a folder's spec: the stored knots
    try:
        return road_module.road_from_table(raw, base=base)
    except road_module.RoadError as err:
        loc = tuple(int(i) if i else name for name, i in
                    re.findall(r"([^.\[\]]+)|\[(\d+)\]", err.key))  # "segments[0].length_m"
        fail(source, ("road", *loc), str(err).removeprefix(f"{err.key}: "))


# The road a results folder's manifest stored (its spec's knots_file may not exist any more).
_ROAD_FALLBACK: ContextVar[dict | None] = ContextVar("drifteval_road_fallback", default=None)


@contextmanager
def stored_road(road: dict | None) -> Iterator[None]:
    """Inside, a spec whose ``[road] knots_file`` does not exist takes ``road`` (a
    :meth:`Road.to_dict`, what a folder's manifest stored) instead: a folder stands alone."""
    token = _ROAD_FALLBACK.set(road)
    try:
        yield
    finally:
        _ROAD_FALLBACK.reset(token)


def arms_of(tables: dict, names: tuple[str, ...], ctrl_opts: dict, source: str
            ) -> tuple[Arm, ...]:
    """One :class:`Arm` per name of the grid: an ``[arms.X]`` table or a bare controller."""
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
                      table.description)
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
                                             **dict(arm.options)}.items())))
        if same in seen:
            fail(source, ("grid", "controller"), f"arms {seen[same]!r} and {arm.name!r} are the "
                 f"same controller {arm.controller!r} with the same options: they would be the "
                 "same runs")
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
                fail(source, loc, "must be vehicle.<field>, <arm>.<option>, scenario.base_mu, "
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
        if not (lo >= 0.0 and hi < loop_config.MAX_LATENCY_S):
            fail(source, loc, f"must lie in [0, {loop_config.MAX_LATENCY_S:g}) s, got {shown}")
    elif what in ("noise", "bias") and channel:
        for end in (lo, hi):
            try:
                loop_config.check_channel(tail, channel, end, noise=what == "noise")
            except loop_config.LoopError as err:
                fail(source, loc, str(err).removeprefix(f"{tail}: ").removeprefix(f"{tail} "))
    else:
        fail(source, loc, "must be loop.latency_s, loop.noise.<channel> or loop.bias.<channel>; "
             f"channels: {', '.join(loop_config.CHANNELS)}")


def check_option_range(source: str, loc: tuple, arm: Arm, option: str, lo: float,
                       hi: float) -> None:
    """A [sensitivity] range ``[lo, hi]`` of ``option`` of ``arm`` is of a numeric option its
    controller declares, both ends allowed."""
    from drifteval.control.options import OptionError
    from drifteval.control.registry import ControllerError, resolve

    try:
        declared = {o.name: o for o in resolve(arm.controller).options}
    except ControllerError as err:
        fail(source, loc, str(err))
    if option not in declared or declared[option].kind not in ("float", "int"):
        numeric = [n for n, o in declared.items() if o.kind in ("float", "int")]
        fail(source, loc, f"unknown numeric option of arm {arm.name!r}; allowed: "
             f"{', '.join(numeric)}")
    try:
        for end in (lo, hi):
            declared[option].check(float(end) if declared[option].kind == "float" else end)
    except OptionError as err:
        fail(source, loc, f"range {show([lo, hi])} leaves what is allowed: {err}")


def _screened_arm(name: str, arms: tuple[str, ...]) -> str | None:
    """The arm a [sensitivity] parameter ``name`` screens an option of (None: another kind of
    parameter), in the order :func:`sensitivity_of` reads the names."""
    head, _, tail = name.partition(".")
    if head in ("vehicle", "ice", "loop", "other") or (head == "scenario" and tail == "base_mu"):
        return None
    return head if head in arms else None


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


# -- the scenarios and controllers of a campaign ----------------------------------------------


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


def check_controllers_of(campaign: Campaign, arms: list[Arm] | None = None) -> None:
    """Each arm's (of ``arms``, default all) options pass its controller's declaration, and its
    factory builds a controller from them (the MPC's only builds an options object here)."""
    from drifteval.control.options import OptionError
    from drifteval.control.registry import ControllerError, make_controller

    arms = campaign.arms if arms is None else arms
    if not arms:
        return
    source = campaign.source
    scen = scenarios.make_scenario(campaign.kind, campaign.v_ref_mps[0], patches=(),
                                   **campaign.scenario_kwargs())
    for arm in arms:
        where = (("arms", arm.name, "options") if arm.name in campaign.arm_tables
                 else ("controller", arm.controller))
        try:
            make_controller(arm.controller, scen, **campaign.options_for(arm.name))
        except OptionError as err:
            fail(source, (*where, err.option), str(err).removeprefix(f"{err.option}: "))
        except ControllerError as err:
            if campaign.options_for(arm.name):
                fail(source, where, str(err))
            raise SpecError(source, f"arm {arm.name!r}", str(err)) from None  # no options
        except (TypeError, ValueError) as err:
            fail(source, where, f"rejected by the {arm.controller} factory: {err}")


def controller_option_names(name: str) -> tuple[str, ...]:
    """Declared option names of a controller (built-in or plugin); () if it cannot load."""
    from drifteval.control.registry import ControllerError, resolve

    try:
        return tuple(o.name for o in resolve(name).options)
    except ControllerError:
        return ()


# -- controllers that are code ----------------------------------------------------------------


def code_arms(campaign: Campaign) -> tuple[tuple[str, str], ...]:
    """``(arm, import path)`` of each arm whose controller is an import path: code, imported
    only by a launch."""
    return _import_paths((a.name, a.controller) for a in campaign.arms)


def code_arms_of_spec(spec: dict[str, Any] | None) -> tuple[tuple[str, str], ...]:
    """:func:`code_arms` of a normalised spec (:meth:`Campaign.to_dict`, a manifest's ``spec``
    or the manifest itself), read without parsing it again."""
    spec = (spec or {}).get("spec", spec) or {}
    tables = spec.get("arms") or {}
    pairs = []
    for name in (spec.get("grid") or {}).get("controller") or []:
        table = tables.get(name)
        ref = table.get("controller") if isinstance(table, dict) else name
        pairs.append((str(name), ref))
    return _import_paths(pairs)


def _import_paths(pairs) -> tuple[tuple[str, str], ...]:
    from drifteval.control.registry import ControllerError, resolve

    out = []
    for name, ref in pairs:
        try:
            if resolve(ref).is_import_path:
                out.append((name, ref))
        except ControllerError:
            pass  # not a controller at all: the spec's checks say so
    return tuple(out)


def code_note(arms: tuple[tuple[str, str], ...], *, listing: bool = False) -> str | None:
    """The one line a command that reads a spec or a folder without launching prints for the
    import-path ``arms`` (:func:`code_arms`), None without any; ``listing``: for the dry run's
    list of runs, which orders their runs as if their ``relative_cost`` were 1."""
    if not arms:
        return None
    refs = ", ".join(repr(r) for r in dict.fromkeys(r for _, r in arms))
    names = ", ".join(repr(a) for a, _ in arms)
    one = len(arms) == 1
    text = (f"note: {'arm' if one else 'arms'} {names} {'names' if one else 'name'} the import "
            f"path{'' if refs.count(',') == 0 else 's'} {refs}; {'it is' if one else 'they are'} "
            f"code and {'is' if one else 'are'} imported only when runs are launched, where "
            f"{'its' if one else 'their'} options are checked")
    if listing:
        text += (f"; this list orders {'its' if one else 'their'} runs as if the factory's "
                 "relative_cost were 1 (the launch may order them otherwise; the run ids are the "
                 "same)")
    return text


def import_line(arms: tuple[tuple[str, str], ...]) -> str | None:
    """The one line a launch prints before it imports the modules of the import-path ``arms``
    (:func:`code_arms`); None without any."""
    if not arms:
        return None
    modules: dict[str, list[str]] = {}
    for name, ref in arms:
        modules.setdefault(ref.partition(":")[0], []).append(name)
    listed = ", ".join(f"{m} (arm{'s' if len(a) > 1 else ''} {', '.join(a)})"
                       for m, a in modules.items())
    return f"importing the controller code the spec names: {listed}"


def check_code(campaign: Campaign) -> tuple[tuple[str, str], ...]:
    """Import the modules of the campaign's import-path arms and check those arms as
    :func:`~drifteval.campaign.spec.parse_campaign` with ``check_controllers="all"`` does: their
    [sensitivity] ranges against the options their factories declare, and each factory
    building a controller from the arm's options (:class:`SpecError` otherwise). A launch calls
    it before any run of a spec parsed with ``"installed"`` (or read back from a folder);
    returns :func:`code_arms`."""
    arms = code_arms(campaign)
    if not arms:
        return arms
    names = tuple(name for name, _ in arms)
    for name, lo, hi in campaign.sensitivity.parameters if campaign.sensitivity else ():
        arm = _screened_arm(name, names)
        if arm is not None:
            check_option_range(campaign.source, ("sensitivity", "parameters", name),
                               campaign.arm(arm), name.partition(".")[2], lo, hi)
    check_controllers_of(campaign, [campaign.arm(name) for name in names])
    return arms
