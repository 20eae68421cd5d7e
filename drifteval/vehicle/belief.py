"""What a controller believes the car is: a model error, as data.

A belief changes fields of the true car (:class:`~drifteval.vehicle.params.VehicleParams`), each
in one of three ways:

- ``("relative", f)``: the believed value is ``f`` times the true one (``f > 0``, finite);
- ``("add", d)``: the true value plus ``d``;
- ``("value", v)``: ``v``, whatever the true car's value.

A field the belief does not name is believed as it is. The centre of gravity: a belief of ``a``
(centre of mass to the front axle) alone moves the centre of mass along the wheelbase, and ``b``
follows so that ``a + b`` stays the true wheelbase (a controller knows where its axles are); so
does ``a`` for a belief of ``b`` alone. A belief of both must keep ``a + b`` the true wheelbase.
The believed car must be a car: every field inside its range (:data:`~.params.BOUNDS`).

A campaign gives beliefs in ``[belief]`` and per arm (docs/interfaces.md); ``drifteval
simulate --belief`` takes them as ``FIELD=F`` (relative), ``FIELD+=D`` / ``FIELD-=D`` (added)
and ``FIELD:=V`` (the value) (:func:`parse_change`).
"""

from __future__ import annotations

import math
import re
from typing import Mapping

from drifteval.vehicle.params import FIELDS, VehicleParamError, VehicleParams, check_field

OPS = ("relative", "add", "value")
WHEELBASE_TOL_M = 1e-6  # a + b of a belief of both: the true wheelbase to within this


class BeliefError(ValueError):
    """A belief that is not a car, or not a belief; ``field`` names the field."""

    def __init__(self, field: str, message: str) -> None:
        self.field = field
        super().__init__(f"{field}: {message}")


def check_change(field: str, op: str, x: float) -> None:
    """:class:`BeliefError` unless ``(op, x)`` is a change of ``field`` a belief may make (the
    believed car is checked by :func:`believed_car`)."""
    if field not in FIELDS:
        raise BeliefError(field, f"is not a vehicle field; allowed: {', '.join(FIELDS)}")
    if op not in OPS:
        raise BeliefError(field, f"the change must be one of {', '.join(OPS)}, got {op!r}")
    if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
        raise BeliefError(field, f"{op} must be a finite number, got {x!r}")
    if op == "relative" and not x > 0.0:
        raise BeliefError(field, f"a relative factor must be > 0, got {x:g}")


def _apply(true: float, op: str, x: float) -> float:
    return true * x if op == "relative" else true + x if op == "add" else float(x)


def believed_values(true: VehicleParams, changes: Mapping[str, tuple[str, float]]
                    ) -> dict[str, float]:
    """The fields a belief changes, with their believed values (``b`` or ``a`` following the
    other to keep the wheelbase); {} for no change."""
    for field, (op, x) in changes.items():
        check_change(field, op, x)
    out = {field: _apply(getattr(true, field), op, x) for field, (op, x) in changes.items()}
    wheelbase = true.a + true.b
    if "a" in out and "b" not in out:
        out["b"] = wheelbase - out["a"]
    elif "b" in out and "a" not in out:
        out["a"] = wheelbase - out["b"]
    elif "a" in out and abs(out["a"] + out["b"] - wheelbase) > WHEELBASE_TOL_M:
        raise BeliefError("a", f"a belief of both a and b must keep the wheelbase a + b = "
                          f"{wheelbase:g} m, got {out['a']:g} + {out['b']:g} = "
                          f"{out['a'] + out['b']:g} m (a belief of a alone moves b with it)")
    return out


def believed_car(true: VehicleParams, changes: Mapping[str, tuple[str, float]]
                 ) -> VehicleParams | None:
    """The car a controller with these beliefs is built with; None if it is the true car."""
    values = believed_values(true, changes)
    for field, value in values.items():
        try:
            check_field(field, value)
        except VehicleParamError as err:
            follows = "" if field in changes else (
                f" (b and a follow each other: b = wheelbase {true.a + true.b:g} m - a)")
            raise BeliefError(field, f"the believed car's {field} would be {value:g}{follows}; "
                              f"{err}") from None
    car = true.replace(**values)
    try:
        car.validate()
    except VehicleParamError as err:
        raise BeliefError(err.field, f"the believed car is no car ({err})") from None
    return None if car == true else car


_CHANGE = re.compile(r"\s*([A-Za-z_][A-Za-z0-9_]*)\s*(\+=|-=|:=|=)\s*(\S.*?)\s*")
_OP_OF = {"=": "relative", "+=": "add", "-=": "add", ":=": "value"}
CLI_FORMS = "FIELD=F (relative), FIELD+=D or FIELD-=D (added), FIELD:=V (the value)"


def parse_change(text: str) -> tuple[str, str, float]:
    """``(field, op, x)`` of a command line's belief: ``m=1.1`` (relative), ``a+=0.05`` and
    ``a-=0.05`` (added), ``m:=1800`` (the believed value itself)."""
    match = _CHANGE.fullmatch(text)
    if match is None:
        raise BeliefError(text.partition("=")[0].strip() or text,
                          f"must be written {CLI_FORMS}, got {text!r}")
    field, sign, number = match.groups()
    try:
        x = float(number)
    except ValueError:
        raise BeliefError(field, f"must be written {CLI_FORMS} with a number, got "
                          f"{text!r}") from None
    op = _OP_OF[sign]
    x = -x if sign == "-=" else x
    check_change(field, op, x)
    return field, op, x
