"""Nominal and proposal densities over a campaign's random parameters, for importance sampling
(:mod:`drifteval.analysis.rare_events` drives them).

Notation, shared with :mod:`~drifteval.analysis.rare_events`:

- a run's random parameters are a row ``x: (d,)`` of floats, one column per random field, in the
  order the fields were given to :meth:`Nominal.from_fields`; a batch is ``X: (n, d)``. A
  :class:`~drifteval.campaign.spec.types.Choice` field's column holds the INDEX of its value
  (0.0, 1.0, ...); a ``Constant`` has no column (:meth:`Nominal.parameters` puts it back).
- ``p`` is the nominal density, the product of the spec's per-field distributions; a proposal
  ``q`` (:class:`Proposal`) is a product of the same form. ``log_p(X)`` and ``log_q(X)`` are
  ``(n,)``. Each field's density is taken against one dominating measure, the same for p and q:
  Lebesgue measure inside the support plus a unit point mass at each finite clip bound of a
  clipped normal. So a draw ON a bound has the atom's probability as its density, and p/q there
  is the ratio of the two atom masses.

One proposal family per nominal kind, each containing its nominal as a member:

- ``Uniform(a, b)``: a Beta(alpha, beta) scaled to [a, b] (the uniform is Beta(1, 1)); refit by
  weighted moments (:class:`BetaShape`);
- ``Normal(m, s, low, high)``, clipped: N(m', s') clipped to the SAME [low, high], so it has
  atoms at the same finite bounds, Phi((low - m')/s') and 1 - Phi((high - m')/s'); refit by the
  weighted mean and sd of the elite, a draw at a bound counted at the bound's value
  (:class:`NormalShape`);
- ``Choice(values)``: categorical, refit by weighted frequencies mixed with the nominal's equal
  chances (:class:`Categorical`).

Floors, so that a refit never collapses onto a point or a bound (the constants below):

- a normal's refit sd is at least the nominal sd (:data:`NORMAL_SD_FLOOR`): a proposal may
  shift and widen, never narrow. With s' > s the likelihood ratio p/q of a normal falls off in
  both tails, with s' = s it is the exponential of a linear function, falling off on the side
  the proposal moved to: no failure far out in a tail carries a huge weight. A narrower
  proposal (s' < s / sqrt(2)) would give the estimate an infinite variance wherever the failure
  region reaches into the tail, and a product of per-field normals cannot follow a failure
  region that is oblique to the axes, where the per-field sds of the elite mix the narrow
  direction with the wide one. A shift alone is already efficient: for a linear limit state at
  b = 4.5 the shifted normal needs about 500 draws for a 20 % half-width;
- a beta's refit variance is at least (:data:`BETA_SD_FLOOR` times the uniform's sd)^2, so a
  refit from a handful of elite draws cannot shrink to a spike that never samples beside them;
- beta shapes >= :data:`BETA_SHAPE_FLOOR` = 0.5: below it a beta puts so much mass within a few
  ulps of its end (P(u < e) ~ e^alpha) that draws round onto the bound. 0.5 (not 1) still lets a
  refit pile mass at BOTH ends when the failures sit at both ends of a range; the price, a
  density that vanishes at an end when a shape exceeds 1, is paid by a defensive share of p in
  the proposal the estimate draws from (below), or by the pooling with the nominal stage
  (:mod:`~drifteval.analysis.rare_events`): either bounds every weight;
- each choice keeps at least :data:`CHOICE_FLOOR` of its nominal probability, so its weight
  p/q is at most 1 / CHOICE_FLOOR.

Every proposal keeps the nominal's support: a beta lives on [a, b], a clipped normal is clipped
to the nominal's bounds, a categorical gives every value a positive chance. Parameters are plain
data (:meth:`Proposal.to_json`), so a resumed campaign rebuilds q_t from its store.

A proposal may carry a defensive share ``alpha`` of the nominal (Hesterberg 1995):
q = alpha p + (1 - alpha) prod_j q_j, a mixture of two products, so every weight p/q is at most
1/alpha whatever the fitted product does (:meth:`Proposal.with_defensive`). The refits fit
the product part only.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any, Mapping, NamedTuple, Sequence

import numpy as np
from scipy import special

from drifteval.campaign.spec.types import Choice, Constant, Normal, Uniform

BETA_SD_FLOOR = 0.1  # a beta refit's sd >= this fraction of the uniform's
NORMAL_SD_FLOOR = 1.0  # a normal refit's sd >= this fraction of the nominal sd (docstring)
BETA_SHAPE_FLOOR = 0.5  # beta alpha, beta >= this (module docstring)
CHOICE_FLOOR = 0.1  # a refit categorical is (1 - floor) * frequencies + floor * nominal
MIN_CONTINUOUS_MASS = 1e-12  # a clipped normal with less inside its bounds is refused
UNIT_EPS = 1e-15  # a beta's log density is evaluated at u clipped to [eps, 1 - eps]
UNIFORM_VARIANCE = 1.0 / 12.0  # of the uniform on [0, 1]
LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)


class DensityError(ValueError):
    """A nominal distribution the library cannot weigh: ``<field>: <why>`` (one line)."""

    def __init__(self, field: str, reason: str) -> None:
        self.field, self.reason = field, reason
        super().__init__(f"{field}: {reason}")


class BetaShape(NamedTuple):
    """A uniform field's proposal: Beta(alpha, beta) on the field's [low, high]."""

    alpha: float
    beta: float


class NormalShape(NamedTuple):
    """A normal field's proposal: N(mean, sd) clipped to the field's [low, high]."""

    mean: float
    sd: float


class Categorical(NamedTuple):
    """A choice field's proposal: the probability of each value, in the field's order."""

    probs: tuple[float, ...]


def blend(new: NamedTuple, old: NamedTuple, smoothing: float) -> NamedTuple:
    """``smoothing * new + (1 - smoothing) * old``, parameter by parameter (the CE smoothing;
    a convex combination keeps shapes above their floors and probabilities summing to one)."""

    def mix(a, b):
        if isinstance(a, tuple):
            return tuple(smoothing * x + (1.0 - smoothing) * y for x, y in zip(a, b))
        return smoothing * a + (1.0 - smoothing) * b

    return type(new)(*(mix(a, b) for a, b in zip(new, old)))


def weighted_mean_var(x: np.ndarray, w: np.ndarray) -> tuple[float, float]:
    """The mean and (biased, weighted-ML) variance of ``x`` under weights ``w`` (any scale)."""
    w = w / w.sum()
    mean = float(w @ x)
    return mean, float(w @ (x - mean) ** 2)


@dataclass(frozen=True)
class UniformField:
    """A ``Uniform(low, high)`` field and its Beta proposals on the same interval."""

    name: str
    low: float
    high: float

    def nominal_params(self) -> BetaShape:
        return BetaShape(1.0, 1.0)

    def sample(self, params: BetaShape, rng: np.random.Generator, n: int) -> np.ndarray:
        u = rng.beta(params.alpha, params.beta, n)
        # the clip only undoes rounding of low + width * u past the bounds
        return np.clip(self.low + (self.high - self.low) * u, self.low, self.high)

    def log_density(self, params: BetaShape, x: np.ndarray) -> np.ndarray:
        width = self.high - self.low
        u = np.clip((x - self.low) / width, UNIT_EPS, 1.0 - UNIT_EPS)
        out = (special.xlogy(params.alpha - 1.0, u) + special.xlog1py(params.beta - 1.0, -u)
               - special.betaln(params.alpha, params.beta) - math.log(width))
        return np.where(self.in_support(x), out, -np.inf)

    def in_support(self, x: np.ndarray) -> np.ndarray:
        return (x >= self.low) & (x <= self.high)

    def fit(self, x: np.ndarray, w: np.ndarray) -> BetaShape:
        """Weighted method of moments in the unit interval, within the floors: the mean is kept
        where both floors can hold (:func:`beta_mean_margin`), the concentration alpha + beta is
        lowered to the variance floor and raised to the shape floor."""
        mean, var = weighted_mean_var((x - self.low) / (self.high - self.low), w)
        margin = beta_mean_margin()
        mean = min(max(mean, margin), 1.0 - margin)
        var = max(var, BETA_SD_FLOOR**2 * UNIFORM_VARIANCE)
        concentration = max(mean * (1.0 - mean) / var - 1.0, 0.0)
        concentration = max(concentration, BETA_SHAPE_FLOOR / min(mean, 1.0 - mean))
        return BetaShape(mean * concentration, (1.0 - mean) * concentration)

    def params_from_json(self, data: Mapping[str, Any]) -> BetaShape:
        return BetaShape(float(data["alpha"]), float(data["beta"]))


@functools.cache
def beta_mean_margin() -> float:
    """The smallest mean m of a beta with both shapes >= :data:`BETA_SHAPE_FLOOR` and variance
    >= the floor: the root in (0, 1/2) of ``floor_shape / m = m (1 - m) / floor_var - 1``, the
    mean at which the two constraints on alpha + beta meet."""
    floor_var = BETA_SD_FLOOR**2 * UNIFORM_VARIANCE
    # times m * floor_var: -m^3 + m^2 - floor_var m - floor_shape floor_var = 0
    roots = np.roots([-1.0, 1.0, -floor_var, -BETA_SHAPE_FLOOR * floor_var])
    real = [r.real for r in roots if abs(r.imag) < 1e-12 and 0.0 < r.real < 0.5]
    return min(real) * (1.0 + 1e-9)  # just inside, against the root's rounding


@dataclass(frozen=True)
class ClippedNormalField:
    """A ``Normal(mean, sd, low, high)`` field: a draw is min(max(N(mean, sd), low), high), so
    each finite bound is an atom. Its proposals are shifted normals clipped to the same bounds."""

    name: str
    mean: float
    sd: float
    low: float
    high: float

    def nominal_params(self) -> NormalShape:
        return NormalShape(self.mean, self.sd)

    def sample(self, params: NormalShape, rng: np.random.Generator, n: int) -> np.ndarray:
        return np.clip(rng.normal(params.mean, params.sd, n), self.low, self.high)

    def log_density(self, params: NormalShape, x: np.ndarray) -> np.ndarray:
        """The normal's log pdf inside, the atom's log probability on a bound, -inf outside."""
        m, s = params
        z = (x - m) / s
        out = -0.5 * z * z - math.log(s) - LOG_SQRT_2PI
        out = np.where(x == self.low, special.log_ndtr((self.low - m) / s), out)
        out = np.where(x == self.high, special.log_ndtr((m - self.high) / s), out)
        return np.where(self.in_support(x), out, -np.inf)

    def in_support(self, x: np.ndarray) -> np.ndarray:
        return (x >= self.low) & (x <= self.high)

    def fit(self, x: np.ndarray, w: np.ndarray) -> NormalShape:
        """Weighted mean and sd of the elite, a draw at a bound counted at the bound's value.
        That under-states the atoms (the normal draws behind them lie beyond the bound), so the
        refit gives an atom less than its share of the elite but never zero; the mean stays in
        [low, high] and the sd >= :data:`NORMAL_SD_FLOOR` times the nominal sd."""
        mean, var = weighted_mean_var(x, w)
        return NormalShape(mean, max(math.sqrt(var), NORMAL_SD_FLOOR * self.sd))

    def params_from_json(self, data: Mapping[str, Any]) -> NormalShape:
        return NormalShape(float(data["mean"]), float(data["sd"]))


@dataclass(frozen=True)
class ChoiceField:
    """A ``Choice(values)`` field (equal chances); its column holds the value's index."""

    name: str
    values: tuple[str, ...]

    def nominal_params(self) -> Categorical:
        k = len(self.values)
        return Categorical((1.0 / k,) * k)

    def sample(self, params: Categorical, rng: np.random.Generator, n: int) -> np.ndarray:
        return rng.choice(len(self.values), size=n, p=params.probs).astype(float)

    def log_density(self, params: Categorical, x: np.ndarray) -> np.ndarray:
        ok = self.in_support(x)
        index = np.where(ok, x, 0).astype(int)
        return np.where(ok, np.log(np.asarray(params.probs))[index], -np.inf)

    def in_support(self, x: np.ndarray) -> np.ndarray:
        return (x == np.round(x)) & (x >= 0) & (x < len(self.values))

    def fit(self, x: np.ndarray, w: np.ndarray) -> Categorical:
        """Weighted frequencies, mixed with the equal chances so none is ever 0."""
        k = len(self.values)
        freq = np.bincount(x.astype(int), weights=w, minlength=k) / w.sum()
        return Categorical(tuple(float(v) for v in (1.0 - CHOICE_FLOOR) * freq + CHOICE_FLOOR / k))

    def params_from_json(self, data: Mapping[str, Any]) -> Categorical:
        return Categorical(tuple(float(v) for v in data["probs"]))


Field = UniformField | ClippedNormalField | ChoiceField


def field_density(name: str, dist: Any) -> Field | None:
    """The density of one spec distribution (None for a ``Constant``: it has no column).
    Raises :class:`DensityError` if it has none: a uniform without finite ``low < high``, a
    normal whose sd is not positive, whose clip interval is empty, or whose clip holds less than
    :data:`MIN_CONTINUOUS_MASS` inside its bounds (all mass in the atoms: a constant in
    disguise, or two atoms without a density between them)."""
    if isinstance(dist, Constant):
        return None
    if isinstance(dist, Uniform):
        if not (math.isfinite(dist.low) and math.isfinite(dist.high) and dist.low < dist.high):
            raise DensityError(name, f"uniform [{dist.low:g}, {dist.high:g}] has no density: "
                                     "it needs finite low < high (a point is a constant)")
        return UniformField(name, float(dist.low), float(dist.high))
    if isinstance(dist, Normal):
        return clipped_normal_field(name, dist)
    if isinstance(dist, Choice):
        if not dist.values:
            raise DensityError(name, "a choice needs at least one value")
        return ChoiceField(name, tuple(dist.values))
    raise DensityError(name, f"{type(dist).__name__} is not a Uniform, Normal, Choice or Constant")


def clipped_normal_field(name: str, dist: Normal) -> ClippedNormalField:
    """:func:`field_density` of a (clipped) normal, refusing one without a density."""
    mean, sd, low, high = (float(v) for v in (dist.mean, dist.sd, dist.low, dist.high))
    if not (math.isfinite(mean) and math.isfinite(sd) and sd > 0.0):
        raise DensityError(name, f"normal [{mean:g}, {sd:g}] needs a finite mean and sd > 0")
    if not low < high:
        raise DensityError(name, f"clip [{low:g}, {high:g}] is empty or a point: "
                                 "it needs low < high")
    inside = continuous_mass(mean, sd, low, high)
    if inside < MIN_CONTINUOUS_MASS:
        raise DensityError(name, f"normal [{mean:g}, {sd:g}] clipped to [{low:g}, {high:g}] has "
                                 f"{inside:.1e} of its mass inside the clip: all of it sits on a "
                                 "bound (a constant)")
    return ClippedNormalField(name, mean, sd, low, high)


def continuous_mass(mean: float, sd: float, low: float, high: float) -> float:
    """Phi((high - mean)/sd) - Phi((low - mean)/sd), computed on the side of the mean the
    interval lies on, so a far tail does not cancel to 0 before it must."""
    a, b = (low - mean) / sd, (high - mean) / sd
    if a > 0.0:
        return float(special.ndtr(-a) - special.ndtr(-b))
    return float(special.ndtr(b) - special.ndtr(a))


@dataclass(frozen=True)
class Nominal:
    """The nominal density p over a campaign's random fields (module docstring for ``X``).

    ``fields``: the fields with a density, in column order; ``constants``: the
    ``(name, value)`` of the fields without (``Constant``), for :meth:`parameters`."""

    fields: tuple[Field, ...]
    constants: tuple[tuple[str, float], ...] = ()

    @classmethod
    def from_fields(cls, distributions: Mapping[str, Any] | Sequence[tuple[str, Any]]) -> Nominal:
        """From ``(name, distribution)`` pairs (or a mapping) of spec distributions; raises
        :class:`DensityError` naming the first field without a density."""
        pairs = list(distributions.items() if isinstance(distributions, Mapping)
                     else distributions)
        densities = [field_density(name, dist) for name, dist in pairs]
        if all(d is None for d in densities):
            raise DensityError("<nominal>", "no random field: every field is a constant")
        constants = tuple((name, d.value) for name, d in pairs if isinstance(d, Constant))
        return cls(tuple(d for d in densities if d is not None), constants)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(f.name for f in self.fields)

    @property
    def dim(self) -> int:
        return len(self.fields)

    def proposal(self) -> Proposal:
        """q = p: the first stage's proposal."""
        return Proposal(self, tuple(f.nominal_params() for f in self.fields))

    def log_p(self, X: np.ndarray) -> np.ndarray:
        """log p of each row of ``X: (n, d)``; -inf outside the support."""
        return self.proposal().log_q(X)

    def in_support(self, X: np.ndarray) -> np.ndarray:
        """Whether each row of ``X: (n, d)`` lies in the nominal support, ``(n,)``."""
        return np.all([f.in_support(X[:, j]) for j, f in enumerate(self.fields)], axis=0)

    def proposal_from_json(self, data: Mapping[str, Any]) -> Proposal:
        """The proposal :meth:`Proposal.to_json` wrote; raises :class:`DensityError` if it was
        written for other fields."""
        rows = list(data["fields"])
        if [r.get("name") for r in rows] != list(self.names):
            raise DensityError("<proposal>", f"written for fields {[r.get('name') for r in rows]},"
                                             f" not {list(self.names)}")
        return Proposal(self, tuple(f.params_from_json(r) for f, r in zip(self.fields, rows)),
                        float(data.get("defensive", 0.0)))

    def parameters(self, X: np.ndarray) -> list[dict[str, float | str]]:
        """Each row of ``X`` as the run's ``{name: value}``: choices as their values, the
        constants added (for the campaign layer, which runs each row)."""
        out = []
        for row in np.atleast_2d(X):
            values: dict[str, float | str] = dict(self.constants)
            for f, v in zip(self.fields, row):
                values[f.name] = f.values[int(v)] if isinstance(f, ChoiceField) else float(v)
            out.append(values)
        return out


@dataclass(frozen=True)
class Proposal:
    """A proposal q over the fields of ``nominal``: one parameter tuple per field, of the
    field's family (module docstring), and ``defensive``, the share alpha of the nominal mixed
    in, q = alpha p + (1 - alpha) prod_j q_j (0: the product alone). Frozen; :meth:`refit`
    makes the next one."""

    nominal: Nominal
    params: tuple[BetaShape | NormalShape | Categorical, ...]
    defensive: float = 0.0

    def sample(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """``X: (n, d)`` drawn from q, field by field in column order (so the draws are a
        function of the generator's state alone); with a defensive share, each draw's
        component first (``rng.random(n) < alpha``: from p), then p's draws, then the product's."""
        if self.defensive == 0.0:
            return self.sample_product(rng, n)
        from_p = rng.random(n) < self.defensive
        X = np.empty((n, self.nominal.dim))
        X[from_p] = self.nominal.proposal().sample(rng, int(from_p.sum()))
        X[~from_p] = self.sample_product(rng, int((~from_p).sum()))
        return X

    def sample_product(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """``X: (n, d)`` from the product part prod_j q_j alone."""
        return np.column_stack([f.sample(p, rng, n)
                                for f, p in zip(self.nominal.fields, self.params)])

    def log_q(self, X: np.ndarray) -> np.ndarray:
        """log q of each row of ``X: (n, d)``; -inf outside the nominal support."""
        log_product = np.sum([f.log_density(p, X[:, j]) for j, (f, p)
                              in enumerate(zip(self.nominal.fields, self.params))], axis=0)
        if self.defensive == 0.0:
            return log_product
        return np.logaddexp(math.log(self.defensive) + self.nominal.log_p(X),
                            math.log1p(-self.defensive) + log_product)

    def refit(self, elite: np.ndarray, weights: np.ndarray, smoothing: float) -> Proposal:
        """The next proposal: each field's family fitted to ``elite: (m, d)`` with ``weights:
        (m,)`` (any scale), then blended with this one, ``smoothing * new + (1 - smoothing) *
        this``; the defensive share is kept."""
        fitted = (f.fit(elite[:, j], weights) for j, f in enumerate(self.nominal.fields))
        return Proposal(self.nominal, tuple(blend(new, old, smoothing)
                                            for new, old in zip(fitted, self.params)),
                        self.defensive)

    def with_defensive(self, share: float) -> Proposal:
        """This proposal's product with the nominal mixed in at ``share`` (0 <= share < 1):
        every weight p/q is then at most 1 / share."""
        if not 0.0 <= share < 1.0:
            raise ValueError(f"defensive share must be in [0, 1), not {share}")
        return Proposal(self.nominal, self.params, float(share))

    def to_json(self) -> dict[str, Any]:
        """Plain data (floats round-trip exactly through JSON): ``{"fields": [{"name": ...,
        <parameter>: ...}, ...]}``, plus ``"defensive": alpha`` when alpha > 0;
        :meth:`Nominal.proposal_from_json` reads it."""
        rows = []
        for f, p in zip(self.nominal.fields, self.params):
            values = {k: list(v) if isinstance(v, tuple) else v for k, v in p._asdict().items()}
            rows.append({"name": f.name, **values})
        return {"fields": rows, **({"defensive": self.defensive} if self.defensive else {})}
