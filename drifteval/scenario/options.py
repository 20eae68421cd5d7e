"""A scenario from the values a user gives one at a time (``drifteval simulate``, ``road``):
the kind, the speed, ice patches as ``AXLE:START_M:LENGTH_M[:MU]``, the friction, the oncoming
car's fields and the car.

:func:`scenario_from_options` applies them to :func:`~drifteval.scenario.scenarios.make_scenario`'s
paper defaults. A bad value raises :class:`~drifteval.scenario.scenarios.ScenarioError` whose
``field`` says which input it was (``kind``, ``v_ref_mps``, ``friction`` for patches off the road,
``friction.patches``, ``friction.base_mu``, ``friction.ice_mu``, ``other.<OtherVehicle field>``),
or the car's :class:`~drifteval.vehicle.params.VehicleParamError` (``field``: ``preset`` or the
car's field), so a caller maps it to its own names and never reads a message.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping, Sequence

from drifteval.scenario.friction import FrictionMap, IcePatch, from_spec_strings
from drifteval.scenario.loop import Jitter, LoopConfig, LoopError
from drifteval.scenario.scenarios import Scenario, ScenarioError, make_scenario
from drifteval.vehicle import params as vehicle_params


def scenario_from_options(
    kind: str,
    v_ref_mps: float | None = None,
    *,
    ice: Sequence[str] | None = None,
    base_mu: float | None = None,
    ice_mu: float | None = None,
    other: Mapping[str, float] | None = None,
    vehicle_preset: str | None = None,
    vehicle: Mapping[str, Any] | None = None,
    loop: Mapping[str, Any] | None = None,
    road: Any = None,
) -> Scenario:
    """Scenario ``kind`` with these changes (None: the scenario's default).

    ``ice``: patch strings (:data:`~drifteval.scenario.friction.SPEC_FORMAT`) replacing the
    scenario's patches, ``()`` for none. ``base_mu``: the snow. ``ice_mu``: the friction of
    every patch. ``other``: :class:`~drifteval.scenario.scenarios.OtherVehicle` fields (S3
    only). ``vehicle_preset``: a name of :data:`~drifteval.vehicle.params.PRESETS`;
    ``vehicle``: car fields to change, SI units. ``loop``: the control loop's
    :class:`~drifteval.scenario.loop.LoopConfig` fields (``latency_s``, ``jitter`` as a
    ``"uniform:LOW:HIGH"`` or ``"normal:MEAN:SD"`` text, clipped at 0, ``noise`` and ``bias``
    mappings of channel to value, ``seed``); its errors have ``field`` ``loop.<what>``.
    ``road``: a :class:`~drifteval.scenario.road.Road` or a preset's name (None: the paper's);
    ``other`` puts the oncoming car on any scenario's road.
    """
    car = vehicle_params.preset(vehicle_preset or vehicle_params.DEFAULT_PRESET)
    for name, value in (vehicle or {}).items():  # each given value, the defaults aside
        vehicle_params.check_field(name, value)
    car = car.replace(**dict(vehicle or {})).validate()
    patches = None
    if ice is not None:
        try:
            patches = from_spec_strings(list(ice))
        except ValueError as err:
            raise ScenarioError("friction.patches", str(err)) from None
    if ice_mu is not None:  # checked even where no patch takes it
        _check(lambda: IcePatch("both", 0.0, 1.0, ice_mu), "friction.ice_mu")
    changes: dict[str, Any] = {"vehicle": car}
    if base_mu is not None:
        _check(lambda: FrictionMap(base_mu=base_mu), "friction.base_mu")
        changes["base_mu"] = base_mu
    if other:
        changes["other"] = dict(other)
    if road is not None:
        changes["road"] = road
    if loop:
        changes["loop"] = _loop(dict(loop))
    scenario = make_scenario(kind, v_ref_mps, patches=patches, **changes)
    if ice_mu is None:
        return scenario
    patches = tuple(dataclasses.replace(p, mu=ice_mu) for p in scenario.patches)
    return scenario.replace(friction=dataclasses.replace(scenario.friction, patches=patches))


JITTER_FORMAT = "uniform:LOW:HIGH or normal:MEAN:SD (seconds; a normal is clipped at 0)"


def _loop(loop: dict[str, Any]) -> LoopConfig:
    text = loop.pop("jitter", None)
    if text is not None:
        kind, *numbers = str(text).split(":")
        try:
            values = [float(x) for x in numbers]
        except ValueError:
            values = []
        if kind not in ("uniform", "normal") or len(values) != 2:
            raise ScenarioError("loop.jitter_s", f"jitter must be {JITTER_FORMAT}, got {text!r}")
        loop["jitter"] = Jitter(kind, *values)
    try:
        return LoopConfig(**loop)
    except LoopError as err:
        raise ScenarioError(err.field, str(err)) from None


def _check(build, field: str):
    """``build()``, its ``ValueError`` as a :class:`ScenarioError` of ``field``."""
    try:
        return build()
    except ValueError as err:
        raise ScenarioError(field, str(err)) from None


def describe_scenario(scenario: Scenario) -> str:
    """One line in the terms of :func:`scenario_from_options`: kind, speed, patches and, in S3,
    the oncoming car."""
    patches = ", ".join(f"{p.axle}:{p.start_m:g}:{p.length_m:g}" for p in scenario.patches)
    text = f"{scenario.kind.upper()} at {scenario.v_ref_mps:g} m/s, ice: {patches or 'none'}"
    o = scenario.other
    if o is not None:
        text += (f"; oncoming car at {o.v0_mps:g} m/s, ice {o.ice_s_m - o.ice_length_m:g}-"
                 f"{o.ice_s_m:g} m, delay {o.reaction_delay_s:g} s, brake {o.brake_level:g}, "
                 f"steer gain {o.steer_gain_radpm:g} rad/m")
    return text
