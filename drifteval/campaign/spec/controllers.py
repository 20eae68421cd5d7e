"""The controllers of a campaign spec: each arm's options against its controller's
declaration (and its factory building a controller from them), a [sensitivity] range of an
option, and the arms whose controller is an import path: code, imported only by a launch
(:func:`check_code`), named by the commands that do not (:func:`code_note`).

Every refusal is :func:`~.types.fail` at a location, as in :mod:`.checks`.
"""

from __future__ import annotations

from typing import Any

from drifteval.campaign.spec.types import Arm, Campaign, SpecError, fail, show
from drifteval.scenario import scenarios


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
