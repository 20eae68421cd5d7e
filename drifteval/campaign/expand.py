"""Campaign -> runs: one :class:`RunSpec` per (set, grid point, speed, arm), each with a stable id.

- Set ``i`` is drawn from ``numpy.random.default_rng`` streams keyed by the campaign seed, ``i``
  and the quantity alone: patch ``j`` field ``f`` (0 start, 1 length, 2 mu) from
  ``[seed, i, j, f]``; the oncoming car's k-th field (S3) from ``[seed, i, 100 + k]``; a car
  field from ``[seed, i, 200, crc32(name)]``; the snow friction ``base_mu`` from
  ``[seed, i, 300]``; a [loop] value ``name`` from ``[seed, i, 400, crc32(name)]`` and the loop's
  noise and jitter seed from ``SeedSequence([seed, i, 401])``. So every arm and speed meets the
  same friction, the same car and the same sensor noise in set i
  (the paper's paired comparison), whatever the number of sets, the run order, the worker count
  or a resume; adding a patch or a car field, or turning a constant into a distribution, leaves
  the other draws alone.
- ``run_id`` is the first 16 hex digits of the SHA-256 of the canonical JSON
  (:mod:`drifteval.campaign.hashing`) of the run's configuration: the full scenario (road,
  friction with the drawn patches, run length, the car, ...), the controller reference with its
  options, the set index and the campaign seed. Neither the campaign's nor the arm's name is in
  it (renaming re-simulates nothing). A car equal to the LC500 default is left out of the hash,
  so the runs of specs written before the car was data keep their ids.
"""

from __future__ import annotations

import functools
import hashlib
import json
import math
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from drifteval.campaign.expand_beliefs import ArmBeliefs, belief_label
from drifteval.campaign.hashing import RUN_ID_HEX, canonical_hash, canonical_json  # noqa: F401
from drifteval.campaign.spec import (PATCH_PARAMETER, PATCH_SIDE, Campaign, Constant, Uniform,
                                    loop_jitter)
from drifteval.scenario.friction import IcePatch
from drifteval.scenario.loop import LoopConfig, round_latency
from drifteval.scenario.scenarios import Scenario, make_scenario
from drifteval.vehicle.params import LC500, preset

_DEFAULT_CAR = LC500.to_dict()


@dataclass(frozen=True)
class RunSpec:
    """Everything one worker needs for one run: small, picklable, JSON-able.

    ``scenario_json`` and ``controller_options_json`` are canonical JSON (so the dataclass stays
    hashable); use :attr:`scenario` and :attr:`controller_options` to read them.
    """

    run_id: str
    campaign: str
    seed: int
    ice_set: int
    controller: str
    v_ref_mps: float
    scenario_json: str
    controller_options_json: str = "{}"
    trace_every: int = 5
    arm: str = ""  # the arm's name ("" in runs stored before arms: the controller)
    vehicle_preset: str = "lc500"
    vehicle_fields: tuple[str, ...] = ()  # car fields the campaign sets (row columns)
    belief_fields: tuple[str, ...] = ()  # car fields some arm believes otherwise (row columns)
    design_json: str = ""  # the set's given values, {parameter: value}; "" if none
    grid_point: str = ""  # its point on the [loop] grid axes (grid_label)
    # an estimate's draw: {"sample_stage", "sample_log_p", "sample_log_q"} as JSON; "" if none
    sample_json: str = ""
    spin_limit_deg: float = 90.0  # [failure] spin_limit_deg: the row's margin_spun_deg

    @property
    def scenario(self) -> Scenario:
        return Scenario.from_dict(json.loads(self.scenario_json))

    @property
    def controller_options(self) -> dict[str, Any]:
        return json.loads(self.controller_options_json)

    @property
    def patches(self) -> list[dict[str, Any]]:
        return json.loads(self.scenario_json)["friction"]["patches"]

    @property
    def kind(self) -> str:
        return json.loads(self.scenario_json)["kind"]

    @property
    def arm_name(self) -> str:
        return self.arm or self.controller

    def config(self) -> dict[str, Any]:
        """What ``run_id`` hashes."""
        return run_config(json.loads(self.scenario_json), self.controller,
                          json.loads(self.controller_options_json), self.ice_set, self.seed)

    def to_dict(self) -> dict[str, Any]:
        return {
            "run_id": self.run_id, "campaign": self.campaign, "seed": self.seed,
            "ice_set": self.ice_set, "controller": self.controller, "v_ref_mps": self.v_ref_mps,
            "scenario": json.loads(self.scenario_json),
            "controller_options": json.loads(self.controller_options_json),
            "trace_every": self.trace_every, "arm": self.arm_name,
            "vehicle_preset": self.vehicle_preset, "vehicle_fields": list(self.vehicle_fields),
            "design_json": self.design_json, "grid_point": self.grid_point,
            "sample_json": self.sample_json, "spin_limit_deg": self.spin_limit_deg,
            **({"belief_fields": list(self.belief_fields)} if self.belief_fields else {}),
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> RunSpec:
        data = dict(data)
        data["scenario_json"] = json.dumps(data.pop("scenario"), sort_keys=True)
        data["controller_options_json"] = json.dumps(data.pop("controller_options"),
                                                     sort_keys=True)
        data["vehicle_fields"] = tuple(data.get("vehicle_fields", ()))
        data["belief_fields"] = tuple(data.get("belief_fields", ()))
        return cls(**data)


def run_config(scenario: dict, controller: str, options: dict, ice_set: int,
               seed: int) -> dict[str, Any]:
    if scenario.get("vehicle") == _DEFAULT_CAR:  # ids of specs from before the car was data
        scenario = {k: v for k, v in scenario.items() if k != "vehicle"}
    return {"scenario": scenario, "controller": controller, "controller_options": options,
            "ice_set": ice_set, "seed": seed}


def run_id_of(config: dict[str, Any]) -> str:
    return canonical_hash(config)[:RUN_ID_HEX]


def _draw(dist, key: list[int]) -> float:
    """``dist`` sampled from ``default_rng(key)``; a constant needs no generator (the draws of
    every distribution are unchanged: a constant never consumed one)."""
    if isinstance(dist, Constant):
        return dist.value
    return dist.sample(np.random.default_rng(key))


def _patch_dicts(campaign: Campaign, i: int) -> list[dict[str, Any]]:
    """The patches of set ``i`` as the scenario's dicts (``IcePatch.to_dict``)."""
    return [
        {"axle": p.axle,
         "start_m": float(_draw(p.start_m, [campaign.seed, i, j, 0])),
         "length_m": float(_draw(p.length_m, [campaign.seed, i, j, 1])),
         "mu": float(_draw(p.mu, [campaign.seed, i, j, 2])),
         **_lateral(campaign.seed, i, j, p)}
        for j, p in enumerate(campaign.patches)
    ]


def _lateral(seed: int, i: int, j: int, p) -> dict[str, Any]:
    """A patch's drawn lateral extent (none for a full-width patch): ``side``, from
    ``default_rng([seed, i, j, 5])`` if it is a choice, and the band ``e_m`` from
    ``[seed, i, j, 3]`` and ``[seed, i, j, 4]``. Keys the full-width draws never used, so
    adding a side changes no other draw."""
    out: dict[str, Any] = {}
    if p.side != "full":
        out["side"] = p.side if isinstance(p.side, str) else _draw(p.side, [seed, i, j, 5])
    if p.e_m is not None:
        out["e_m"] = [float(_draw(p.e_m[0], [seed, i, j, 3])),
                      float(_draw(p.e_m[1], [seed, i, j, 4]))]
    return out


def ice_set(campaign: Campaign, i: int) -> tuple[IcePatch, ...]:
    """The patches of ice set ``i`` (0-based): a function of the seed, ``i`` and the patch specs."""
    if i < 0:
        raise ValueError(f"ice set index must be >= 0, got {i}")
    return tuple(IcePatch(**d) for d in _patch_dicts(campaign, i))


def other_set(campaign: Campaign, i: int) -> dict[str, float]:
    """The [other] distributions of set ``i`` (S3's oncoming car), drawn from
    ``default_rng([seed, i, 100 + k])`` for the k-th field in name order; constants as given.
    Grid axes (lists) are not included (see :attr:`Campaign.other_grid`)."""
    out = {}
    for k, (name, dist) in enumerate(campaign.other):
        if not isinstance(dist, tuple):
            out[name] = _draw(dist, [campaign.seed, i, 100 + k])
    return out


def vehicle_set(campaign: Campaign, i: int) -> dict[str, float]:
    """The [vehicle] distributions and constants of set ``i``: field ``name`` from
    ``default_rng([seed, i, 200, crc32(name)])``. Grid axes are not included."""
    out = {}
    for name, dist in campaign.vehicle:
        if not isinstance(dist, tuple):
            out[name] = _draw(dist, [campaign.seed, i, 200, zlib.crc32(name.encode())])
    return out


def base_mu_of_set(campaign: Campaign, i: int) -> float | None:
    """The snow friction of set ``i`` (``default_rng([seed, i, 300])``); None: the default."""
    if campaign.base_mu is None:
        return None
    return _draw(campaign.base_mu, [campaign.seed, i, 300])


# -- per-set draws, a block of sets at a time --------------------------------------------------
#
# The first value of ``default_rng(key).random()`` is the first 64-bit output of a PCG64 seeded
# by ``SeedSequence(key)``; a uniform draw ``Generator.uniform(low, high)`` is
# ``low + (high - low) * random()``. Constructing a Generator costs ~20 us, a run of S2 with
# three random patch lengths needs three per set: at 10^6 runs that alone was a minute. So the
# uniform draws of a block of sets are computed here directly, SeedSequence's hash vectorised
# over the block with numpy and PCG64's first step in Python integers (numpy's
# bit_generator.pyx and pcg64.h, in their order): the same bits (tests/test_expand_draws.py
# compares them with numpy's for many keys; :func:`_fast_draws_hold` checks a few at first
# use and falls back to numpy's Generators if they ever differ). Normal draws use numpy's
# Generator as before.

_SS_INIT_A, _SS_MULT_A = 0x43B0D7E5, 0x931E8875  # SeedSequence's hash constants
_SS_INIT_B, _SS_MULT_B = 0x8B51F9DD, 0x58F38DED
_SS_MIX_L, _SS_MIX_R = 0xCA01F9DD, 0x4973F715
_PCG64_MULT = (2549297995355413924 << 64) + 4865540595714422341  # PCG_DEFAULT_MULTIPLIER_128
_M32, _M64, _M128 = (1 << 32) - 1, (1 << 64) - 1, (1 << 128) - 1
DRAW_BLOCK = 2048  # sets per block of draws


def _uint32_words(n: int) -> list[int]:
    """An entropy integer as SeedSequence reads it: 32-bit words, least significant first."""
    words = [n & _M32]
    while n > _M32:
        n >>= 32
        words.append(n & _M32)
    return words


def first_randoms(prefix: tuple[int, ...], sets: range, suffix: tuple[int, ...]) -> list[float]:
    """``default_rng([*prefix, i, *suffix]).random()`` for each ``i`` of ``sets`` (each
    ``0 <= i < 2**32``, every key word a non-negative integer), without a Generator."""
    n = len(sets)
    if n == 0:
        return []
    if sets.start < 0 or sets[-1] > _M32 or sets.step != 1:
        raise ValueError(f"set indices must be consecutive in [0, 2**32), got {sets}")
    u32 = np.uint32
    cols = [np.full(n, w, u32) for x in prefix for w in _uint32_words(x)]
    cols.append(np.arange(sets.start, sets.stop, dtype=u32))
    cols += [np.full(n, w, u32) for x in suffix for w in _uint32_words(x)]
    hash_const = _SS_INIT_A

    def hashmix(value):
        nonlocal hash_const
        value = value ^ u32(hash_const)
        hash_const = (hash_const * _SS_MULT_A) & _M32
        value = value * u32(hash_const)
        return value ^ (value >> u32(16))

    def mix(x, y):
        result = x * u32(_SS_MIX_L) - y * u32(_SS_MIX_R)
        return result ^ (result >> u32(16))

    # SeedSequence.mix_entropy, pool size 4
    pool = [hashmix(cols[k] if k < len(cols) else np.zeros(n, u32)) for k in range(4)]
    for src in range(4):
        for dst in range(4):
            if src != dst:
                pool[dst] = mix(pool[dst], hashmix(pool[src]))
    for src in range(4, len(cols)):
        for dst in range(4):
            pool[dst] = mix(pool[dst], hashmix(cols[src]))
    # SeedSequence.generate_state(4, np.uint64): 8 words, paired little-endian
    hash_const, words = _SS_INIT_B, []
    for k in range(8):
        value = pool[k % 4] ^ u32(hash_const)
        hash_const = (hash_const * _SS_MULT_B) & _M32
        value = value * u32(hash_const)
        words.append((value ^ (value >> u32(16))).astype(np.uint64))
    state = [(words[2 * k] | (words[2 * k + 1] << np.uint64(32))).tolist() for k in range(4)]
    out = []
    for s0, s1, s2, s3 in zip(*state):
        # pcg64_set_seed (srandom: state 0, step, add the seed, step), then one step and the
        # XSL-RR output; next_double keeps its top 53 bits
        inc = ((((s2 << 64) | s3) << 1) | 1) & _M128
        s = (inc + ((s0 << 64) | s1)) & _M128
        s = (s * _PCG64_MULT + inc) & _M128
        s = (s * _PCG64_MULT + inc) & _M128
        x, rot = (s >> 64) ^ (s & _M64), s >> 122
        x = ((x >> rot) | (x << (64 - rot))) & _M64
        out.append((x >> 11) * (1.0 / 9007199254740992.0))
    return out


@functools.lru_cache(maxsize=1)
def _fast_draws_hold() -> bool:
    """Whether :func:`first_randoms` and ``low + (high - low) * u`` give numpy's bits here
    (a few keys, once per process)."""
    keys = ((2025,), (0,), (2**63 - 1,), (2**32,))
    for prefix in keys:
        got = first_randoms(prefix, range(3, 7), (1, 300))
        for i, u in zip(range(3, 7), got):
            rng = np.random.default_rng([*prefix, i, 1, 300])
            if float(rng.uniform(0.1, 14.7)) != 0.1 + (14.7 - 0.1) * u:
                return False
    return True


def _column(seed: int, dist, suffix: tuple[int, ...], sets: range) -> list[float]:
    """``dist`` drawn for each set of ``sets`` from ``default_rng([seed, i, *suffix])``: the
    values of :func:`_draw`."""
    if isinstance(dist, Constant):
        return [dist.value] * len(sets)
    if isinstance(dist, Uniform) and _fast_draws_hold():
        low, span = dist.low, dist.high - dist.low
        return [low + span * u for u in first_randoms((seed,), sets, suffix)]
    return [_draw(dist, [seed, i, *suffix]) for i in sets]


class SetDraws(NamedTuple):
    """What set ``i`` drew: the patches (``IcePatch`` fields, before a design point), the
    [other] and [vehicle] distributions' values, the snow friction (None: the default), the
    [loop] distributions' values and the loop's seed (0 without a [loop])."""

    patches: list[dict[str, Any]]
    other: dict[str, float]
    vehicle: dict[str, float]
    base_mu: float | None
    loop: dict[str, float] = {}
    loop_seed: int = 0


def loop_seed(seed: int, i: int) -> int:
    """The noise and jitter seed of set ``i``: the same for every arm and speed."""
    return int(np.random.SeedSequence([seed, i, 401]).generate_state(1)[0])


def loop_config(campaign: Campaign, values: dict[str, float], seed: int) -> LoopConfig:
    """The scenario's loop of one set and [loop] grid point (``values``: latency_s,
    noise.<channel>, bias.<channel>); a drawn latency rounded to the plant step."""
    latency = round_latency(values.get("latency_s", 0.0))
    parts: dict[str, dict[str, float]] = {"noise": {}, "bias": {}}
    for name, value in values.items():
        head, _, channel = name.partition(".")
        if head in parts:
            parts[head][channel] = float(value)
    jitter = None if campaign.loop_jitter is None else loop_jitter(campaign.loop_jitter)
    return LoopConfig(latency_s=latency, jitter=jitter, noise=parts["noise"], bias=parts["bias"],
                      seed=seed)


def iter_set_draws(campaign: Campaign, sets: range | None = None,
                   block: int = DRAW_BLOCK) -> Iterator[SetDraws]:
    """The draws of each set of ``sets`` (default: all), as :func:`ice_set`, :func:`other_set`,
    :func:`vehicle_set` and :func:`base_mu_of_set` give them, computed ``block`` sets at a
    time."""
    sets = range(campaign.sets) if sets is None else sets
    seed = campaign.seed
    patch_sites = [(p.axle, (p.start_m, (j, 0)), (p.length_m, (j, 1)), (p.mu, (j, 2)))
                   for j, p in enumerate(campaign.patches)]
    other_sites = [(name, dist, (100 + k,)) for k, (name, dist) in enumerate(campaign.other)
                   if not isinstance(dist, tuple)]
    car_sites = [(name, dist, (200, zlib.crc32(name.encode()))) for name, dist in campaign.vehicle
                 if not isinstance(dist, tuple)]
    loop_sites = [(name, dist, (400, zlib.crc32(name.encode()))) for name, dist in campaign.loop
                  if not isinstance(dist, tuple)]
    has_loop = campaign.has_loop
    lateral = [p if p.lateral else None for p in campaign.patches]
    for first in range(sets.start, sets.stop, block):
        chunk = range(first, min(first + block, sets.stop))
        patches = [(axle, *(_column(seed, d, key, chunk) for d, key in fields))
                   for axle, *fields in patch_sites]
        others = [(name, _column(seed, d, key, chunk)) for name, d, key in other_sites]
        cars = [(name, _column(seed, d, key, chunk)) for name, d, key in car_sites]
        loops = [(name, _column(seed, d, key, chunk)) for name, d, key in loop_sites]
        mus = (_column(seed, campaign.base_mu, (300,), chunk) if campaign.base_mu is not None
               else [None] * len(chunk))
        for k in range(len(chunk)):
            yield SetDraws(
                [{"axle": axle, "start_m": float(s[k]), "length_m": float(length[k]),
                  "mu": float(mu[k]),
                  **(_lateral(seed, chunk[k], j, lateral[j]) if lateral[j] else {})}
                 for j, (axle, s, length, mu) in enumerate(patches)],
                {name: col[k] for name, col in others},
                {name: col[k] for name, col in cars},
                mus[k],
                {name: col[k] for name, col in loops},
                loop_seed(seed, chunk[k]) if has_loop else 0,
            )


_DESIGNS: dict[str, np.ndarray] = {}


def design(campaign: Campaign) -> np.ndarray:
    """The [sensitivity] design, ``(n_points, k)``: SALib's Morris trajectories (r of them,
    ``levels`` grid levels) seeded by the campaign seed, so a resume or another worker gets the
    same points. Computed once per process and spec."""
    from SALib.sample import morris

    sens = campaign.sensitivity
    key = campaign.spec_hash()
    if key not in _DESIGNS:
        problem = {"num_vars": len(sens.parameters), "names": [n for n, _, _ in sens.parameters],
                   "bounds": [[lo, hi] for _, lo, hi in sens.parameters]}
        _DESIGNS[key] = morris.sample(problem, N=sens.trajectories, num_levels=sens.levels,
                                      seed=campaign.seed % 2**32)
    return _DESIGNS[key]


def design_point(campaign: Campaign, i: int) -> dict[str, float | str]:
    """The values set ``i`` is given instead of its draws ({} for a set that keeps them): a
    [sensitivity] design point, a search's or an estimate's point (``campaign.points``) or a
    fixed set (``[[fixed_sets]]``, its ``loop.seed`` apart: :func:`set_loop_seed`)."""
    if campaign.points:
        return dict(campaign.points[i]["values"])
    if campaign.fixed_sets:
        return {k: v for k, v in campaign.fixed_sets[i] if k != LOOP_SEED}
    if campaign.sensitivity is None:
        return {}
    row = design(campaign)[i]
    return {name: float(x) for (name, _, _), x in zip(campaign.sensitivity.parameters, row)}


LOOP_SEED = "loop.seed"  # a fixed set's noise seed: the set it was exported from had it


def set_loop_seed(campaign: Campaign, i: int, drawn: int) -> int:
    """The loop's noise seed of set ``i``: a fixed set's own ``loop.seed``, else ``drawn``."""
    if campaign.fixed_sets:
        return int(dict(campaign.fixed_sets[i]).get(LOOP_SEED, drawn))
    return drawn


class PointScope(NamedTuple):
    """Which runs of a point's set there are: a search's or an estimate's point is run at one
    speed and [loop] grid point, by some arms (its stage's)."""

    v_ref_mps: float
    grid_point: str
    arms: frozenset[str]


def point_scope(campaign: Campaign, i: int) -> PointScope | None:
    """The scope of set ``i`` (None: every speed, grid point and arm, as any other set)."""
    if not campaign.points:
        return None
    point = campaign.points[i]
    return PointScope(float(point["v_ref_mps"]), point["grid_point"], frozenset(point["arms"]))


def sample_json(campaign: Campaign, i: int) -> str:
    """An estimate's point's sample columns as JSON ("" for any other set)."""
    if not campaign.points or "stage" not in campaign.points[i]:
        return ""
    point = campaign.points[i]
    return json.dumps({"sample_stage": int(point["stage"]), "sample_log_p": point["log_p"],
                       "sample_log_q": point["log_q"]}, sort_keys=True)


def _apply_design(point: dict[str, float], patches: list[dict[str, Any]],
                  option_kinds: dict[str, dict[str, str]], options):
    """Split a design point into car fields, base_mu, patches, other-car fields, [loop] values,
    per-arm options (integer options rounded; ``option_kinds``: arm -> option -> declared
    kind) and belief factors."""
    car, other, loop, base_mu, patches, options = {}, {}, {}, None, [dict(p) for p in patches], {
        k: dict(v) for k, v in options.items()}
    belief = {}
    for name, value in point.items():
        head, _, tail = name.partition(".")
        if head == "vehicle":
            car[tail] = value
        elif head == "belief":
            belief[tail] = value
        elif head == "loop":
            loop[tail] = value
        elif head == "other":
            other[tail] = value
        elif head == "scenario":
            base_mu = value
        elif head == "ice" and PATCH_SIDE.fullmatch(name):  # a side of a Choice
            patches[int(PATCH_SIDE.fullmatch(name).group(1))]["side"] = str(value)
        elif head == "ice":
            j, field = PATCH_PARAMETER.fullmatch(name).groups()
            patches[int(j)][field] = float(value)
        elif head in options:  # an option of an arm
            kind = option_kinds[head].get(tail)
            options[head][tail] = int(round(value)) if kind == "int" else value
    return car, other, loop, base_mu, tuple(patches), options, belief


def _option_kinds(campaign: Campaign, *, load_code: bool = True) -> dict[str, dict[str, str]]:
    """Declared kind of every option, per arm (read once per expansion, not per set); ``{}``
    for an arm the design does not screen. ``load_code`` False: an import-path arm whose options
    the design screens raises :class:`~drifteval.control.registry.CodeNotLoaded` (its integer
    options are rounded, which changes the run ids, and only its code declares which they are)."""
    from drifteval.control.registry import CodeNotLoaded, resolve

    if campaign.sensitivity is None:
        return {}
    screened = {n.partition(".")[0] for n, _, _ in campaign.sensitivity.parameters}
    kinds = {}
    for a in campaign.arms:
        info = resolve(a.controller)
        if a.name not in screened:
            kinds[a.name] = {}
        elif info.is_import_path and not load_code:
            raise CodeNotLoaded(
                f"[sensitivity] screens options of arm {a.name!r}, whose run ids depend on the "
                f"kinds its controller declares; it names the import path {a.controller!r}, "
                "code imported only when runs are launched (drifteval run or resume)")
        else:
            kinds[a.name] = {o.name: o.kind for o in info.options}
    return kinds


def arm_cost(campaign: Campaign, *, load_code: bool = True) -> dict[str, float]:
    """Relative run time per arm (its controller's ``relative_cost``; 1 if it cannot load).
    ``load_code`` False: 1 for an arm that names an import path too, whose module is not
    imported for it (the order changes no run id)."""
    from drifteval.control.registry import ControllerError, resolve

    costs = {}
    for arm in campaign.arms:
        try:
            info = resolve(arm.controller)
            costs[arm.name] = 1.0 if info.is_import_path and not load_code else info.relative_cost
        except ControllerError:
            costs[arm.name] = 1.0
    return costs


class _Template:
    """The JSON of one speed's scenario with its per-set parts left open, so a run's scenario
    JSON and its id's canonical JSON are a ``str.format`` of fixed text and three small dumps
    instead of a Scenario, a dict and a whole canonical encoding per run (10^6 runs must expand
    in seconds). ``run_id`` stays the hash of :func:`run_config`'s canonical JSON: this is the
    same string, assembled (checked against the plain path in tests/test_campaign_spec.py)."""

    OPEN = ("friction", "vehicle", "other")

    def __init__(self, scenario: dict[str, Any]) -> None:
        # "loop" and "belief" are open only where the scenario has them: a campaign without
        # [loop] keeps its JSON, a run whose controller knows the true car has no "belief"
        optional = tuple(key for key in ("loop", "belief") if key in scenario)
        marks = {key: f"\x00{key}\x00" for key in self.OPEN + optional}
        filled = {**scenario, **marks}
        self.plain = self._format(json.dumps(filled, sort_keys=True), marks)
        self.canon = self._format(canonical_json(filled), marks)
        no_car = {k: v for k, v in filled.items() if k != "vehicle"}
        self.canon_no_car = self._format(canonical_json(no_car), marks)

    @staticmethod
    def _format(text: str, marks: dict[str, str]) -> str:
        """``text`` as a format string: its braces doubled, each quoted mark ``{key}``."""
        text = text.replace("{", "{{").replace("}", "}}")
        for key, mark in marks.items():
            quoted = json.dumps(mark)
            if text.count(quoted) > 1:
                raise ValueError(f"the scenario holds {key!r} twice")
            text = text.replace(quoted, "{" + key + "}")
        return text


class _FrictionFormat:
    """The friction's JSON for the campaign's patches (their axles fixed), as
    ``json.dumps(sort_keys=True)`` and as :func:`canonical_json` would write it (keys sorted:
    axle, length_m, mu, start_m; floats by ``repr``): one %-format each, filled per set."""

    def __init__(self, axles: list[str], lateral: bool = False) -> None:
        self.lateral = lateral  # patches with a side or a band: written by json, not a template
        self.plain = ('{"base_mu": %r, "patches": [' + ", ".join(
            '{"axle": "%s", "length_m": %%r, "mu": %%r, "start_m": %%r}' % a for a in axles)
            + "]}")
        self.canon = ('{"base_mu":%r,"patches":[' + ",".join(
            '{"axle":"%s","length_m":%%r,"mu":%%r,"start_m":%%r}' % a for a in axles) + "]}")

    def json(self, base_mu: float, patches: tuple[dict[str, Any], ...]) -> tuple[dict, dict]:
        if self.lateral:
            friction = {"base_mu": base_mu, "patches": list(patches)}
            return ({"friction": json.dumps(friction, sort_keys=True)},
                    {"friction": canonical_json(friction)})
        values = [base_mu]
        for p in patches:
            values += (p["length_m"], p["mu"], p["start_m"])
        if not all(map(math.isfinite, values)):
            raise ValueError("a drawn ice patch is not finite")  # validation makes this impossible
        values = tuple(values)
        return {"friction": self.plain % values}, {"friction": self.canon % values}


class RunKey(NamedTuple):
    """A run's id and grid point, without what a worker needs to run it (cheaper to make: the
    expected runs and the dry run need only this)."""

    run_id: str
    arm: str
    controller: str
    v_ref_mps: float
    ice_set: int
    grid_point: str = ""

    @property
    def arm_name(self) -> str:
        return self.arm


def grid_label(loop: dict, belief: str = "") -> str:
    """A [loop] and [belief] grid point's label, ``"loop.latency_s=0.02"``, "" for a campaign
    without such grid axes: the summary's ``grid_point`` column (``belief``: the [belief]
    point's part, :func:`~.expand_beliefs.belief_label`). The loop's settings and the beliefs
    are conditions of the study, each with its own table rows; [vehicle] and [other] grid points
    are pooled in the summary (their values are row columns: ``drifteval query`` splits them)."""
    return ", ".join([f"loop.{k}={v:g}" for k, v in loop.items()] + ([belief] if belief else []))


def condition_grid(campaign: Campaign) -> list[tuple[dict, dict, str]]:
    """Every [loop] and [belief] grid point, ``(loop point, belief point, label)``, in
    expansion order (the loop's axes outermost)."""
    return [(loop, belief, grid_label(loop, belief_label(campaign, belief)))
            for loop in campaign.loop_grid for belief in campaign.belief_grid]


def grid_labels(campaign: Campaign) -> list[str]:
    """Every grid point's label, in expansion order."""
    return [label for _, _, label in condition_grid(campaign)]


class RunGroup(NamedTuple):
    """The runs of one set at one [vehicle] and [other] grid point: every speed and arm, one
    draw. ``patches``, ``base_mu`` and ``car`` (every field) are the scenario's, as the dry run
    lists them; ``runs`` are :class:`RunSpec` (or :class:`RunKey`)."""

    ice_set: int
    patches: tuple[dict[str, Any], ...]
    base_mu: float
    car: dict[str, Any]
    runs: list


def iter_runs(campaign: Campaign) -> Iterator[RunSpec]:
    """Every run of ``campaign``, generated one at a time: by set, car grid point, [other] grid
    point and speed, and within them the costliest arms first (the order changes no result;
    ending on cheap runs keeps the pool's tail short)."""
    for group in iter_run_groups(campaign):
        yield from group.runs


def iter_run_keys(campaign: Campaign) -> Iterator[RunKey]:
    """The :class:`RunKey` of every run of :func:`iter_runs`, in its order."""
    for group in iter_run_groups(campaign, specs=False):
        yield from group.runs


def iter_run_groups(campaign: Campaign, *, specs: bool = True) -> Iterator[RunGroup]:
    """The runs of :func:`iter_runs`, in its order, grouped by set and grid point; ``specs``:
    as :class:`RunSpec`, else as :class:`RunKey` (the same ids).

    Run specs are for running: their order reads each arm's ``relative_cost``, importing the
    module an import-path arm names. Run keys are for the dry run, ``status`` and the tables,
    which import no such module: those arms count as cost 1, so their keys may come in another
    order than their specs (with the same ids), and a [sensitivity] design that screens their
    options raises :class:`~drifteval.control.registry.CodeNotLoaded` (:func:`_option_kinds`).
    Built-in and entry-point arms are ordered alike either way."""
    costs = arm_cost(campaign, load_code=specs)
    arms = sorted(campaign.arms, key=lambda a: -costs[a.name])  # stable: grid order within
    car0 = preset(campaign.vehicle_preset).to_dict()
    design_fields = tuple(n.partition(".")[2] for n, _, _ in (
        campaign.sensitivity.parameters if campaign.sensitivity else ()) if n.startswith("vehicle."))
    fields = tuple(sorted({*campaign.vehicle_fields, *design_fields}))
    base_options = {a.name: campaign.options_for(a.name) for a in arms}
    option_kinds = _option_kinds(campaign, load_code=specs)
    scen_opts = campaign.scenario_kwargs()
    speeds, other0, base_mu0 = [], None, None
    loop0 = {"loop": LoopConfig()} if campaign.has_loop else {}
    beliefs = ArmBeliefs(campaign) if campaign.has_belief else None
    for v in campaign.v_ref_mps:  # validated (spec), then opened
        scenario = make_scenario(campaign.kind, v, patches=(), **scen_opts, **loop0).to_dict()
        believing = _Template({**scenario, "belief": {}}) if beliefs else None
        speeds.append((float(v), _Template(scenario), believing))
        other0, base_mu0 = scenario["other"], scenario["friction"]["base_mu"]
    vehicle_grid, other_grid, conditions = (campaign.vehicle_grid, campaign.other_grid,
                                            condition_grid(campaign))
    dumps = json.dumps
    form = _RunForm(campaign, specs, fields, campaign.belief_fields,
                    f"{float(campaign.seed)!r}", float(campaign.failure.spin_limit_deg))

    def arm_parts(options: dict[str, dict[str, Any]]) -> list[tuple[Any, str, str]]:
        """Per arm: the arm, its options' JSON and the head of its id's canonical JSON: the
        canonical JSON of :func:`run_config` (keys sorted: controller, controller_options,
        ice_set, scenario, seed) is ``head + set index + scenario + seed``."""
        return [(arm, dumps(options[arm.name], sort_keys=True),
                 f'{{"controller":{dumps(arm.controller)},"controller_options":'
                 f'{canonical_json(options[arm.name])},"ice_set":') for arm in arms]

    fixed_arms = arm_parts(base_options) if campaign.sensitivity is None else None
    given_sets = bool(campaign.points or campaign.fixed_sets)  # values given, options not
    screen_seed = loop_seed(campaign.seed, 0) if campaign.has_loop else 0
    friction_format = _FrictionFormat([p.axle for p in campaign.patches],
                                      any(p.lateral for p in campaign.patches))
    car_json: dict[tuple, tuple[str, str, bool, dict[str, Any]]] = {}
    for i, drawn in enumerate(iter_set_draws(campaign)):
        scope = point_scope(campaign, i)
        if fixed_arms is not None and not given_sets:  # the draws, the same options every set
            design_json, arm_info = "", fixed_arms
            d_car, d_other, d_loop, d_mu, patches = {}, {}, {}, None, tuple(drawn.patches)
            d_belief = {}
        else:  # given values: a design point (options too), a fixed set's, a search's point
            dpoint = design_point(campaign, i)
            design_json = dumps(dpoint, sort_keys=True) if dpoint else ""
            d_car, d_other, d_loop, d_mu, patches, options, d_belief = _apply_design(
                dpoint, drawn.patches, option_kinds, base_options)
            arm_info = fixed_arms if fixed_arms is not None else arm_parts(options)
        sample = sample_json(campaign, i)
        drawn_other = {**drawn.other, **d_other}
        drawn_car = {**drawn.vehicle, **d_car}
        mu = drawn.base_mu if d_mu is None else d_mu
        base_mu = float(base_mu0 if mu is None else mu)
        open_plain, open_canon = friction_format.json(base_mu, patches)
        set_json = f'{float(i)!r},"scenario":'
        for car_point in vehicle_grid:
            changes = tuple(sorted((k, float(x)) for k, x in {**drawn_car, **car_point}.items()))
            if changes not in car_json:  # one car for every set unless the spec varies it
                if len(car_json) > 64:
                    car_json.clear()
                car = {**car0, **dict(changes)}
                car_json[changes] = (dumps(car, sort_keys=True), canonical_json(car),
                                     car == _DEFAULT_CAR, car)
            open_plain["vehicle"], open_canon["vehicle"], default_car, car = car_json[changes]
            for point in other_grid:
                if other0 is not None:
                    other = {**other0, **{k: float(x) for k, x in {**drawn_other, **point}.items()}}
                    open_plain["other"] = dumps(other, sort_keys=True)
                    open_canon["other"] = canonical_json(other)
                else:
                    open_plain["other"] = open_canon["other"] = "null"
                runs = []
                for loop_point, belief_point, label in conditions:
                    if scope is not None and label != scope.grid_point:
                        continue
                    believed = (beliefs.of_set(car, i, belief_point, d_belief) if beliefs
                                else None)
                    if campaign.has_loop:
                        # a screening's points share one noise stream (paired differences)
                        seed = (set_loop_seed(campaign, i, drawn.loop_seed)
                                if fixed_arms is not None else screen_seed)
                        loop = loop_config(campaign, {**drawn.loop, **loop_point, **d_loop},
                                           seed).to_dict()
                        open_plain["loop"] = dumps(loop, sort_keys=True)
                        open_canon["loop"] = canonical_json(loop)
                    for v, plain_tmpl, belief_tmpl in speeds:
                        if scope is not None and v != scope.v_ref_mps:
                            continue
                        in_scope = (arm_info if scope is None else
                                    [a for a in arm_info if a[0].name in scope.arms])
                        runs += form.runs(
                            (plain_tmpl, belief_tmpl), _by_belief(in_scope, believed),
                            open_plain, open_canon, default_car, set_json, v, i, label,
                            design_json, sample)
                yield RunGroup(i, patches, base_mu, car, runs)


@dataclass(frozen=True)
class _RunForm:
    """What every run of an expansion shares, and the step that makes one speed's runs of one
    set and grid point from the scenario's open parts (:meth:`runs`)."""

    campaign: Campaign
    specs: bool  # RunSpec (True) or RunKey (False)
    fields: tuple[str, ...]  # the row's vehicle_<field> columns
    belief_fields: tuple[str, ...]  # the row's belief_<field> columns
    seed_json: str
    spin_limit: float

    def runs(self, templates: tuple, groups: list, open_plain: dict, open_canon: dict,
             default_car: bool, set_json: str, v: float, i: int, label: str,
             design_json: str, sample: str) -> list:
        """The runs of ``groups`` (arms grouped by their believed car's JSON parts,
        :func:`_by_belief`) at speed ``v`` of set ``i`` and grid point ``label``:
        ``templates`` the speed's scenario without and with a belief, ``set_json`` the id's
        canonical JSON from the set index on."""
        sha256, c = hashlib.sha256, self.campaign
        out: list = []
        for belief_json, arms_of_it in groups:
            tmpl = templates[0] if belief_json is None else templates[1]
            if belief_json is not None:
                open_plain["belief"], open_canon["belief"] = belief_json
            canon_format = tmpl.canon_no_car if default_car else tmpl.canon
            tail = f'{set_json}{canon_format.format_map(open_canon)},"seed":{self.seed_json}}}'
            if not self.specs:
                out += [RunKey(sha256((head + tail).encode()).hexdigest()[:RUN_ID_HEX],
                               arm.name, arm.controller, v, i, label)
                        for arm, _, head in arms_of_it]
                continue
            scenario_json = tmpl.plain.format_map(open_plain)
            out += [RunSpec(
                run_id=sha256((head + tail).encode()).hexdigest()[:RUN_ID_HEX],
                campaign=c.name, seed=c.seed, ice_set=i, controller=arm.controller,
                v_ref_mps=v, scenario_json=scenario_json, controller_options_json=options_plain,
                trace_every=c.trace_every, arm=arm.name, vehicle_preset=c.vehicle_preset,
                vehicle_fields=self.fields, belief_fields=self.belief_fields,
                design_json=design_json, grid_point=label, sample_json=sample,
                spin_limit_deg=self.spin_limit,
            ) for arm, options_plain, head in arms_of_it]
        return out


def _by_belief(arm_info: list, believed: dict | None) -> list[tuple[Any, list]]:
    """The arms of ``arm_info`` grouped by their believed car's JSON parts (None: the true
    car), in their order; one group of every arm without beliefs."""
    if believed is None:
        return [(None, arm_info)]
    groups: dict[Any, list] = {}
    for part in arm_info:
        groups.setdefault(believed[part[0].name], []).append(part)
    return list(groups.items())


def expand(campaign: Campaign) -> list[RunSpec]:
    """All runs of ``campaign`` as a list, in :func:`iter_runs` order."""
    return list(iter_runs(campaign))
