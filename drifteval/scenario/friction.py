"""Tyre-road friction along the road: snow baseline, ice patches on one axle or both.

- Baseline ``mu = 0.4``: mean of the SHRP2 winter control-loss friction distribution
  (paper Sec. IV-C).
- Ice ``mu = 0.1``: recorded ice patches drop to 0.1-0.2; the paper models them at 0.1 (Sec. IV-C).
- A patch covers ``s in [start_m, start_m + length_m)`` (sharp edges). Where patches overlap
  under a wheel the lowest mu wins; a patch replaces the baseline inside it, so a patch may also
  be grippier than the baseline.

A patch says which wheels it acts on in two ways, side by side:

- ``axle`` (always): "front", "rear" or "both", the paper's abstraction (Sec. V-B): the patch
  acts on the wheels of that axle only, whatever their lateral position;
- its lateral extent (optional, at most one of the two):

  - ``side = "full"`` (the default): the whole road width, as in the paper;
  - ``side = "left"`` / ``"right"``: the ego lane's left / right wheel track, i.e. the half of
    the ego lane left of its centre ``e in [e_ref, e_ref + w/2)`` or right of it
    ``[e_ref - w/2, e_ref)`` (``e_ref`` the scenario's lane centre, ``w`` the lane width; a car
    centred in its lane has its wheels at ``e_ref +- track/2``): split-mu, one side on ice;
  - ``e_m = (e_from, e_to)``: a band ``e in [e_from, e_to)`` in road coordinates (m, e positive to
    the left of the centreline).

  A wheel reads a patch where both its ``s`` and its ``e`` are inside. The sides need the lane,
  so they become bands when the map is packed for the plant (:meth:`FrictionMap.to_arrays`).
- Which ``(s, e)`` a wheel sees is the caller's business (the plant: the wheel's own position,
  :func:`drifteval.vehicle.double_track.wheel_s` and ``wheel_e``).

``FrictionMap`` is the static description (numpy queries); ``FrictionMap.to_arrays()`` packs it into
``FrictionArrays`` of a fixed size ``MAX_PATCHES`` for ``mu_at_jax`` inside jitted code, so one
compilation serves any number of patches up to that size.

Serialise a patch with :meth:`IcePatch.to_dict`: a full-width patch gives exactly the four fields
it always had (run ids hash it), ``IcePatch(**d)`` reads both forms.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Iterable, NamedTuple

import numpy as np

if TYPE_CHECKING:
    from drifteval.scenario.road import Road

SNOW_MU = 0.4  # paper Sec. IV-C (SHRP2 mean)
ICE_MU = 0.1  # paper Sec. IV-C
MAX_MU = 1.5  # above any tyre-road value; guards against typos such as 40 for 0.40
MAX_PATCHES = 8
AXLES = ("front", "rear", "both")
SIDES = ("full", "left", "right")
SPEC_FORMAT = ("AXLE:START_M:LENGTH_M[:MU][:SIDE] with AXLE one of front, rear, both and SIDE "
               "one of full, left, right (e.g. 'rear:415:10' or 'both:300:40:0.1:left')")
# S2's patch positions (paper Sec. V-B); length: midpoint of the Monte Carlo's 5-15 m (Sec. VI-B).
PAPER_S2_STARTS_M = (("front", 147.0), ("rear", 415.0), ("both", 600.0))
PAPER_S2_LENGTH_M = 10.0

_INERT_MU = 1.0e9  # stands in for "no patch here" inside the min over patches
# The band of a full-width patch: wider than any road, so the lateral test never excludes a wheel.
FULL_WIDTH_E_M = 1.0e9


@dataclass(frozen=True)
class IcePatch:
    """A low-friction interval ``[start_m, start_m + length_m)`` on one axle or both, over the
    full road width (default), one wheel track of the ego lane (``side``) or a band ``e_m``."""

    axle: str  # "front" | "rear" | "both"
    start_m: float
    length_m: float
    mu: float = ICE_MU
    side: str = "full"  # "full" | "left" | "right" (the ego lane's wheel tracks)
    e_m: tuple[float, float] | None = None  # (e_from, e_to) [m], e positive to the left

    def __post_init__(self) -> None:
        if self.axle not in AXLES:
            raise ValueError(f"IcePatch axle must be one of {', '.join(AXLES)}, got {self.axle!r}")
        if not math.isfinite(self.start_m):
            raise ValueError(f"IcePatch start_m must be finite, got {self.start_m!r}")
        if not (math.isfinite(self.length_m) and self.length_m > 0.0):
            raise ValueError(
                f"IcePatch length_m must be positive and finite, got {self.length_m!r}"
            )
        if not (math.isfinite(self.mu) and 0.0 < self.mu <= MAX_MU):
            raise ValueError(f"IcePatch mu must be in (0, {MAX_MU}], got {self.mu!r}")
        if self.side not in SIDES:
            raise ValueError(f"IcePatch side must be one of {', '.join(SIDES)}, got {self.side!r}")
        if self.e_m is not None:
            if self.side != "full":
                raise ValueError(
                    f"IcePatch takes side or e_m, not both: got side={self.side!r}, "
                    f"e_m={self.e_m!r}"
                )
            object.__setattr__(self, "e_m", _band(self.e_m))
        object.__setattr__(self, "start_m", float(self.start_m))
        object.__setattr__(self, "length_m", float(self.length_m))
        object.__setattr__(self, "mu", float(self.mu))

    @property
    def end_m(self) -> float:
        return self.start_m + self.length_m

    @property
    def on_front(self) -> bool:
        return self.axle in ("front", "both")

    @property
    def on_rear(self) -> bool:
        return self.axle in ("rear", "both")

    @property
    def full_width(self) -> bool:
        return self.side == "full" and self.e_m is None

    def band_m(self, e_ref_m: float | None = None, lane_width_m: float | None = None):
        """``(e_lo, e_hi)``: the patch covers ``e_lo <= e < e_hi``. A side needs the ego lane's
        centre ``e_ref_m`` and width ``lane_width_m``; a full-width patch is
        ``(-FULL_WIDTH_E_M, FULL_WIDTH_E_M)``."""
        if self.e_m is not None:
            return self.e_m
        if self.side == "full":
            return -FULL_WIDTH_E_M, FULL_WIDTH_E_M
        if e_ref_m is None or lane_width_m is None:
            raise ValueError(
                f"IcePatch side {self.side!r} needs the ego lane's centre e_ref_m and its "
                f"lane_width_m, got e_ref_m={e_ref_m!r}, lane_width_m={lane_width_m!r}"
            )
        if not (math.isfinite(e_ref_m) and math.isfinite(lane_width_m) and lane_width_m > 0.0):
            raise ValueError(
                f"IcePatch side {self.side!r} needs a finite e_ref_m and a positive finite "
                f"lane_width_m, got e_ref_m={e_ref_m!r}, lane_width_m={lane_width_m!r}"
            )
        e_ref, half = float(e_ref_m), 0.5 * float(lane_width_m)
        return (e_ref, e_ref + half) if self.side == "left" else (e_ref - half, e_ref)

    def to_dict(self) -> dict:
        """JSON-ready fields; ``side`` and ``e_m`` only when not the default, so a full-width
        patch is exactly ``dataclasses.asdict`` of the four fields it always had (run ids)."""
        d = {"axle": self.axle, "start_m": self.start_m, "length_m": self.length_m, "mu": self.mu}
        if self.side != "full":
            d["side"] = self.side
        if self.e_m is not None:
            d["e_m"] = list(self.e_m)
        return d


def _band(e_m) -> tuple[float, float]:
    """``e_m`` as a pair of floats ``e_from < e_to``, both finite (a JSON list reads too)."""
    try:
        e_from, e_to = (float(v) for v in e_m)
    except (TypeError, ValueError):
        raise ValueError(
            f"IcePatch e_m must be a pair (e_from, e_to) of numbers in m, got {e_m!r}"
        ) from None
    if not (math.isfinite(e_from) and math.isfinite(e_to)):
        raise ValueError(f"IcePatch e_m must be finite (e_from, e_to) in m, got {e_m!r}")
    if not e_from < e_to:
        raise ValueError(f"IcePatch e_m must have e_from < e_to, got {e_m!r}")
    return e_from, e_to


class FrictionArrays(NamedTuple):
    """``FrictionMap`` as float64 jax arrays (a pytree); patch arrays are ``(MAX_PATCHES,)``.

    Padding entries have ``start = end = 0`` and ``on_front = on_rear = 0``: they never apply.
    ``e_lo, e_hi``: the lateral band ``[e_lo, e_hi)``; full width ``-+FULL_WIDTH_E_M``.
    """

    base_mu: object  # () array
    start: object
    end: object
    mu: object
    on_front: object  # 1.0 where the patch acts on the front axle
    on_rear: object
    e_lo: object
    e_hi: object


@dataclass(frozen=True)
class FrictionMap:
    """Baseline friction plus ice patches; queries by path position ``s`` [m] and axle."""

    base_mu: float = SNOW_MU
    patches: tuple[IcePatch, ...] = ()

    def __post_init__(self) -> None:
        if not (math.isfinite(self.base_mu) and 0.0 < self.base_mu <= MAX_MU):
            raise ValueError(f"FrictionMap base_mu must be in (0, {MAX_MU}], got {self.base_mu!r}")
        patches = tuple(self.patches)
        for patch in patches:
            if not isinstance(patch, IcePatch):
                raise ValueError(f"FrictionMap patches must be IcePatch objects, got {patch!r}")
        object.__setattr__(self, "base_mu", float(self.base_mu))
        object.__setattr__(self, "patches", patches)

    def mu_at(self, s, axle: str, e=None, *, e_ref_m: float | None = None,
              lane_width_m: float | None = None) -> np.ndarray:
        """Friction coefficient seen by ``axle`` ("front" or "rear") at ``s`` and lateral position
        ``e`` (broadcast together). ``e = None``: by axle only, every patch taken over the full
        width (as :func:`mu_at_jax` without ``e``). Sides need ``e_ref_m`` and ``lane_width_m``
        (see :meth:`IcePatch.band_m`)."""
        if axle not in ("front", "rear"):
            raise ValueError(f"axle must be 'front' or 'rear', got {axle!r}")
        s = np.asarray(s, dtype=float)
        if e is not None:
            s, e = np.broadcast_arrays(s, np.asarray(e, dtype=float))
        patch_mu = np.full(s.shape, np.inf)
        for patch in self.patches:
            if patch.on_front if axle == "front" else patch.on_rear:
                inside = (s >= patch.start_m) & (s < patch.end_m)
                if e is not None:
                    lo, hi = patch.band_m(e_ref_m, lane_width_m)
                    inside &= ~((e < lo) | (e >= hi))  # as mu_at_jax (NaN e: not excluded)
                patch_mu = np.where(inside, np.minimum(patch_mu, patch.mu), patch_mu)
        return np.where(np.isfinite(patch_mu), patch_mu, self.base_mu)

    def mu_front(self, s) -> np.ndarray:
        return self.mu_at(s, "front")

    def mu_rear(self, s) -> np.ndarray:
        return self.mu_at(s, "rear")

    def to_arrays(self, max_patches: int = MAX_PATCHES, *, e_ref_m: float | None = None,
                  lane_width_m: float | None = None) -> FrictionArrays:
        """Pack into fixed-size jax arrays, padded with inert patches; at most ``max_patches``.
        Sides become bands of the ego lane centred at ``e_ref_m``, ``lane_width_m`` wide (needed
        only when a patch has a side)."""
        from drifteval._jax import jnp

        n = len(self.patches)
        if n > max_patches:
            raise ValueError(
                f"FrictionMap has {n} patches, more than the fixed size {max_patches} that the "
                f"jitted models are compiled for"
            )
        pad = max_patches - n
        bands = [p.band_m(e_ref_m, lane_width_m) for p in self.patches]

        def column(values):
            return jnp.asarray(list(values) + [0.0] * pad, dtype=jnp.float64)

        return FrictionArrays(
            base_mu=jnp.asarray(self.base_mu, dtype=jnp.float64),
            start=column(p.start_m for p in self.patches),
            end=column(p.end_m for p in self.patches),
            mu=column(p.mu for p in self.patches),
            on_front=column(float(p.on_front) for p in self.patches),
            on_rear=column(float(p.on_rear) for p in self.patches),
            e_lo=column(lo for lo, _ in bands),
            e_hi=column(hi for _, hi in bands),
        )

    def validate_on_road(self, road: Road, e_ref_m: float | None = None) -> None:
        validate_on_road(self.patches, road, e_ref_m=e_ref_m)


def mu_at_jax(arrays: FrictionArrays, s, front, e=None):
    """Friction at ``s`` (and lateral position ``e``) for a front (``front`` = 1.0 / True) or
    rear (0.0 / False) wheel.

    Pure and jax-traceable; ``s`` (and ``e``, the same shape) is a scalar or an array of any
    shape, the result has its shape. ``e = None``: by axle only, the bands not tested.

    The lateral test only ever removes patches from ``covered`` (``~(e < e_lo | e >= e_hi)``),
    and a full-width patch's band excludes no ``e``, NaN included: with full-width patches the
    result is the by-``s`` result bit for bit.
    """
    from drifteval._jax import jnp

    front = jnp.asarray(front, dtype=jnp.float64)
    acts = front * arrays.on_front + (1.0 - front) * arrays.on_rear > 0.5  # (P,)
    s_ = jnp.expand_dims(jnp.asarray(s, dtype=jnp.float64), -1)  # (..., 1)
    covered = acts & (s_ >= arrays.start) & (s_ < arrays.end)  # (..., P)
    if e is not None:
        e_ = jnp.expand_dims(jnp.asarray(e, dtype=jnp.float64), -1)
        covered = covered & ~((e_ < arrays.e_lo) | (e_ >= arrays.e_hi))
    lowest = jnp.min(jnp.where(covered, arrays.mu, _INERT_MU), axis=-1)
    return jnp.where(jnp.any(covered, axis=-1), lowest, arrays.base_mu)


def parse_patch_spec(spec: str, mu: float = ICE_MU) -> IcePatch:
    """Parse one CLI patch ``AXLE:START_M:LENGTH_M[:MU][:SIDE]``; ``mu`` is used when MU is
    left out; SIDE is one of :data:`SIDES` (default full)."""
    fields = [f.strip() for f in str(spec).split(":")]
    side = "full"
    if len(fields) in (4, 5) and fields[-1].lower() in SIDES:
        side = fields.pop().lower()
    elif len(fields) in (4, 5) and fields[-1] and fields[-1][0].isalpha():
        raise ValueError(f"bad ice patch {spec!r}: side {fields[-1]!r} is not one of "
                         f"{', '.join(SIDES)}")
    if len(fields) not in (3, 4):
        raise ValueError(f"bad ice patch {spec!r}: expected {SPEC_FORMAT}")
    axle = fields[0].lower()
    if axle not in AXLES:
        raise ValueError(
            f"bad ice patch {spec!r}: axle {fields[0]!r} is not one of {', '.join(AXLES)}"
        )
    try:
        numbers = [float(f) for f in fields[1:]]
    except ValueError:
        raise ValueError(
            f"bad ice patch {spec!r}: START_M, LENGTH_M and MU must be numbers; "
            f"expected {SPEC_FORMAT}"
        ) from None
    patch_mu = numbers[2] if len(numbers) == 3 else mu
    try:
        return IcePatch(axle=axle, start_m=numbers[0], length_m=numbers[1], mu=patch_mu,
                        side=side)
    except ValueError as err:
        raise ValueError(f"bad ice patch {spec!r}: {err}") from None


def from_spec_strings(specs: Iterable[str] | str, mu: float = ICE_MU) -> tuple[IcePatch, ...]:
    """Parse CLI patches ``["front:147:10", "rear:415:12:0.15", ...]`` (see ``SPEC_FORMAT``),
    at most :data:`MAX_PATCHES` (the size the jitted models are compiled for)."""
    if isinstance(specs, str):
        specs = [specs]
    patches = tuple(parse_patch_spec(spec, mu=mu) for spec in specs)
    if len(patches) > MAX_PATCHES:
        raise ValueError(f"takes at most {MAX_PATCHES} ice patches (got {len(patches)})")
    return patches


def paper_s2_patches(
    length_m: float = PAPER_S2_LENGTH_M, mu: float = ICE_MU
) -> tuple[IcePatch, ...]:
    """The three patches of scenario S2: front at 147 m, rear at 415 m, both axles at 600 m."""
    return tuple(IcePatch(axle, start, length_m, mu) for axle, start in PAPER_S2_STARTS_M)


def validate_on_road(
    patches: FrictionMap | Iterable[IcePatch], road: Road, e_ref_m: float | None = None
) -> None:
    """Raise ``ValueError`` if a patch starts before ``s = 0`` or ends beyond the road's end, or
    its band lies outside the road's edges. A side's band (the ego lane's half left or right of
    ``e_ref_m``, default the road's right-lane centre) is checked too."""
    if isinstance(patches, FrictionMap):
        patches = patches.patches
    lane_centre = road.e_ref_m if e_ref_m is None else e_ref_m
    for patch in patches:
        if patch.start_m < 0.0 or patch.end_m > road.length_m:
            raise ValueError(
                f"ice patch {patch.axle} at {patch.start_m:g}-{patch.end_m:g} m is not on the road "
                f"(s from 0 to {road.length_m:g} m)"
            )
        if patch.full_width:
            continue
        lo, hi = patch.band_m(lane_centre, road.lane_width_m)
        if lo < road.right_edge_m or hi > road.left_edge_m:
            what = f"e_m {patch.e_m!r}" if patch.e_m is not None else f"side {patch.side!r}"
            raise ValueError(
                f"ice patch {patch.axle} at {patch.start_m:g}-{patch.end_m:g} m: {what} covers e "
                f"from {lo:g} to {hi:g} m, not within the road's edges ({road.right_edge_m:g} to "
                f"{road.left_edge_m:g} m)"
            )
