"""Tyre-road friction along the road: snow baseline, ice patches on one axle or both.

- Baseline ``mu = 0.4``: mean of the SHRP2 winter control-loss friction distribution
  (paper Sec. IV-C).
- Ice ``mu = 0.1``: recorded ice patches drop to 0.1-0.2; the paper models them at 0.1 (Sec. IV-C).
- A patch acts on the front axle, the rear axle or both, over ``s in [start_m, start_m + length_m)``
  (sharp edges). Where patches overlap on an axle the lowest mu wins; a patch replaces the
  baseline inside it, so a patch may also be grippier than the baseline.
- Which ``s`` an axle sees is the caller's business (e.g. the axle's own path position).

``FrictionMap`` is the static description (numpy queries); ``FrictionMap.to_arrays()`` packs it into
``FrictionArrays`` of a fixed size ``MAX_PATCHES`` for ``mu_at_jax`` inside jitted code, so one
compilation serves any number of patches up to that size.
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
SPEC_FORMAT = "AXLE:START_M:LENGTH_M[:MU] with AXLE one of front, rear, both (e.g. 'rear:415:10')"
# S2's patch positions (paper Sec. V-B); length: midpoint of the Monte Carlo's 5-15 m (Sec. VI-B).
PAPER_S2_STARTS_M = (("front", 147.0), ("rear", 415.0), ("both", 600.0))
PAPER_S2_LENGTH_M = 10.0

_INERT_MU = 1.0e9  # stands in for "no patch here" inside the min over patches


@dataclass(frozen=True)
class IcePatch:
    """A low-friction interval ``[start_m, start_m + length_m)`` on one axle or both."""

    axle: str  # "front" | "rear" | "both"
    start_m: float
    length_m: float
    mu: float = ICE_MU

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


class FrictionArrays(NamedTuple):
    """``FrictionMap`` as float64 jax arrays (a pytree); patch arrays are ``(MAX_PATCHES,)``.

    Padding entries have ``start = end = 0`` and ``on_front = on_rear = 0``: they never apply.
    """

    base_mu: object  # () array
    start: object
    end: object
    mu: object
    on_front: object  # 1.0 where the patch acts on the front axle
    on_rear: object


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

    def mu_at(self, s, axle: str) -> np.ndarray:
        """Friction coefficient seen by ``axle`` ("front" or "rear") at ``s`` (any shape)."""
        if axle not in ("front", "rear"):
            raise ValueError(f"axle must be 'front' or 'rear', got {axle!r}")
        s = np.asarray(s, dtype=float)
        patch_mu = np.full(s.shape, np.inf)
        for patch in self.patches:
            if patch.on_front if axle == "front" else patch.on_rear:
                inside = (s >= patch.start_m) & (s < patch.end_m)
                patch_mu = np.where(inside, np.minimum(patch_mu, patch.mu), patch_mu)
        return np.where(np.isfinite(patch_mu), patch_mu, self.base_mu)

    def mu_front(self, s) -> np.ndarray:
        return self.mu_at(s, "front")

    def mu_rear(self, s) -> np.ndarray:
        return self.mu_at(s, "rear")

    def to_arrays(self, max_patches: int = MAX_PATCHES) -> FrictionArrays:
        """Pack into fixed-size jax arrays, padded with inert patches; at most ``max_patches``."""
        import jax.numpy as jnp

        n = len(self.patches)
        if n > max_patches:
            raise ValueError(
                f"FrictionMap has {n} patches, more than the fixed size {max_patches} that the "
                f"jitted models are compiled for"
            )
        pad = max_patches - n

        def column(values):
            return jnp.asarray(list(values) + [0.0] * pad, dtype=jnp.float64)

        return FrictionArrays(
            base_mu=jnp.asarray(self.base_mu, dtype=jnp.float64),
            start=column(p.start_m for p in self.patches),
            end=column(p.end_m for p in self.patches),
            mu=column(p.mu for p in self.patches),
            on_front=column(float(p.on_front) for p in self.patches),
            on_rear=column(float(p.on_rear) for p in self.patches),
        )

    def validate_on_road(self, road: Road) -> None:
        validate_on_road(self.patches, road)


def mu_at_jax(arrays: FrictionArrays, s, front):
    """Friction at ``s`` for a front (``front`` = 1.0 / True) or rear (0.0 / False) wheel.

    Pure and jax-traceable; ``s`` is a scalar or an array of any shape, the result has its shape.
    """
    import jax.numpy as jnp

    front = jnp.asarray(front, dtype=jnp.float64)
    acts = front * arrays.on_front + (1.0 - front) * arrays.on_rear > 0.5  # (P,)
    s_ = jnp.expand_dims(jnp.asarray(s, dtype=jnp.float64), -1)  # (..., 1)
    covered = acts & (s_ >= arrays.start) & (s_ < arrays.end)  # (..., P)
    lowest = jnp.min(jnp.where(covered, arrays.mu, _INERT_MU), axis=-1)
    return jnp.where(jnp.any(covered, axis=-1), lowest, arrays.base_mu)


def parse_patch_spec(spec: str, mu: float = ICE_MU) -> IcePatch:
    """Parse one CLI patch ``AXLE:START_M:LENGTH_M[:MU]``; ``mu`` is used when MU is left out."""
    fields = [f.strip() for f in str(spec).split(":")]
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
        return IcePatch(axle=axle, start_m=numbers[0], length_m=numbers[1], mu=patch_mu)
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


def validate_on_road(patches: FrictionMap | Iterable[IcePatch], road: Road) -> None:
    """Raise ``ValueError`` if a patch starts before ``s = 0`` or ends beyond the road's end."""
    if isinstance(patches, FrictionMap):
        patches = patches.patches
    for patch in patches:
        if patch.start_m < 0.0 or patch.end_m > road.length_m:
            raise ValueError(
                f"ice patch {patch.axle} at {patch.start_m:g}-{patch.end_m:g} m is not on the road "
                f"(s from 0 to {road.length_m:g} m)"
            )
