"""The control loop's imperfections as scenario data: latency, timing jitter, sensor noise and bias.

A run's loop is ideal unless its scenario carries a :class:`LoopConfig` (``Scenario.loop``):

- **latency**: the command computed from the measurement at ``t`` acts on the plant from
  ``t + latency_s`` (exactly as it would have acted at once: its ramp from ``u_start`` to
  ``u_end`` over one control period starts then); until then the plant keeps the previous
  command. ``latency_s`` is a whole number of plant steps (1 ms), below :data:`MAX_LATENCY_S`.
- **jitter**: an extra delay per control step, drawn from ``jitter`` (a uniform or clipped
  normal distribution of seconds, never below 0) with the run's loop seed, rounded to the plant
  step. Deterministic: the same seed gives the same delays, whatever the machine's load.
- **sensing**: additive Gaussian noise (standard deviation ``noise[channel]``) and a constant
  offset (``bias[channel]``) on each measured channel of :data:`CHANNELS`, drawn per control
  instant from the loop seed. The controller sees only the noisy measurement; the metrics and
  the trace's state columns are the true state.

The loop seed comes from the campaign seed and the ice set alone, so every arm and speed of set
``i`` meets the same noise and jitter sequence (common random numbers, as for the ice). The
mechanics live in :mod:`drifteval.sim.loop`; the actuators' lags and rate limit are the car's
(``VehicleParams.steer_tau_s``, ``torque_tau_s``, ``steer_rate_limit_radps``).

Channel names carry their unit, as the spec's keys do (degrees where a person reads degrees):
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

PLANT_STEP_S = 0.001  # the plant's RK4 step (drifteval.sim.plant.DT_PLANT_S)
MAX_LATENCY_S = 1.0  # latency + the largest jitter; beyond it a typo, not a car
# Measured channel -> (what it perturbs, factor from the key's unit to SI). ``omega_radps`` is
# every wheel speed (each its own draw); the single-track state's axle speeds average them.
CHANNELS: dict[str, tuple[str, float]] = {
    "beta_deg": ("sideslip at the CoM", math.pi / 180.0),
    "r_radps": ("yaw rate", 1.0),
    "V_mps": ("speed at the CoM", 1.0),
    "e_m": ("lateral offset from the centreline", 1.0),
    "dphi_deg": ("velocity heading error to the road", math.pi / 180.0),
    "s_m": ("position along the road", 1.0),
    "omega_radps": ("each wheel speed", 1.0),
    "delta_deg": ("applied steering angle (Measurement.u_applied)", math.pi / 180.0),
}
__doc__ += "".join(f"\n- ``{name}``: {what}" for name, (what, _) in CHANNELS.items()) + "\n"
JITTER_KINDS = ("uniform", "normal")


class LoopError(ValueError):
    """A bad loop value; ``field`` names it (``"loop.latency_s"``, ``"loop.noise.beta_deg"``)."""

    def __init__(self, field: str, message: str) -> None:
        self.field = field
        super().__init__(message)


@dataclass(frozen=True)
class Jitter:
    """A per-step extra delay in seconds: ``uniform`` on ``[a, b]`` or ``normal`` with mean ``a``
    and standard deviation ``b``, clipped to ``[low, high]``."""

    kind: str
    a: float
    b: float
    low: float = 0.0
    high: float = math.inf

    @property
    def support(self) -> tuple[float, float]:
        """The delays it can give (an unclipped normal: up to 6 standard deviations)."""
        if self.kind == "uniform":
            return self.a, self.b
        return self.low, min(self.high, self.a + 6.0 * self.b)

    def to_dict(self) -> dict[str, Any]:
        if self.kind == "uniform":
            return {"uniform": [self.a, self.b]}
        # JSON has no infinity: an open upper clip is null
        return {"normal": [self.a, self.b],
                "clip": [self.low, self.high if math.isfinite(self.high) else None]}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Jitter:
        if "uniform" in data:
            return cls("uniform", *map(float, data["uniform"]))
        low, high = data.get("clip", [0.0, None])
        return cls("normal", *map(float, data["normal"]), float(low),
                   math.inf if high is None else float(high))


@dataclass(frozen=True)
class LoopConfig:
    """One run's loop (module docstring); seconds, SI units inside the channels' own units."""

    latency_s: float = 0.0
    jitter: Jitter | None = None
    noise: tuple[tuple[str, float], ...] = ()  # sorted (channel, standard deviation) pairs
    bias: tuple[tuple[str, float], ...] = ()  # sorted (channel, offset) pairs
    seed: int = 0  # noise and jitter stream (drifteval.campaign.expand: from seed and set)

    def __post_init__(self) -> None:
        if isinstance(self.noise, dict):
            object.__setattr__(self, "noise", tuple(sorted(self.noise.items())))
        if isinstance(self.bias, dict):
            object.__setattr__(self, "bias", tuple(sorted(self.bias.items())))
        if isinstance(self.jitter, dict):
            object.__setattr__(self, "jitter", Jitter.from_dict(self.jitter))
        check_latency("loop.latency_s", self.latency_s)
        object.__setattr__(self, "latency_s", float(self.latency_s))
        if self.jitter is not None:
            check_jitter("loop.jitter_s", self.jitter, self.latency_s)
        for what, pairs in (("noise", self.noise), ("bias", self.bias)):
            for name, value in pairs:
                check_channel(f"loop.{what}.{name}", name, value, noise=what == "noise")
            object.__setattr__(self, what, tuple((n, float(v)) for n, v in pairs))
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or not 0 <= self.seed < 2**32:
            raise LoopError("loop.seed", f"loop seed must be an integer in [0, 2^32), got {self.seed!r}")

    # -- derived -------------------------------------------------------------------------------

    @property
    def latency_steps(self) -> int:
        return int(round(self.latency_s / PLANT_STEP_S))

    @property
    def max_delay_s(self) -> float:
        return self.latency_s + (0.0 if self.jitter is None else self.jitter.support[1])

    @property
    def has_timing(self) -> bool:
        """Whether a command acts later than at once (latency or jitter)."""
        return self.latency_s > 0.0 or (self.jitter is not None and self.jitter.support[1] > 0.0)

    @property
    def has_sensing(self) -> bool:
        return any(v != 0.0 for _, v in self.noise + self.bias)

    @property
    def ideal(self) -> bool:
        return not (self.has_timing or self.has_sensing)

    def noise_si(self) -> dict[str, float]:
        return {name: v * CHANNELS[name][1] for name, v in self.noise}

    def bias_si(self) -> dict[str, float]:
        return {name: v * CHANNELS[name][1] for name, v in self.bias}

    # -- serialisation -------------------------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {"latency_s": self.latency_s, "noise": dict(self.noise),
                             "bias": dict(self.bias), "seed": self.seed}
        d["jitter"] = None if self.jitter is None else self.jitter.to_dict()
        return d

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> LoopConfig:
        data = dict(data)
        unknown = sorted(set(data) - {"latency_s", "jitter", "noise", "bias", "seed"})
        if unknown:
            raise LoopError("loop", f"unknown loop field(s) {', '.join(unknown)}; allowed: "
                            "latency_s, jitter, noise, bias, seed")
        jitter = data.get("jitter")
        return cls(latency_s=data.get("latency_s", 0.0),
                   jitter=None if jitter is None else Jitter.from_dict(jitter),
                   noise=tuple(sorted((data.get("noise") or {}).items())),
                   bias=tuple(sorted((data.get("bias") or {}).items())),
                   seed=int(data.get("seed", 0)))


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def check_latency(key: str, value: Any) -> float:
    """``value`` as seconds if it is a valid latency, else :class:`LoopError` naming ``key``."""
    allowed = (f"a number of seconds in [0, {MAX_LATENCY_S:g}) that is a whole number of "
               f"{PLANT_STEP_S * 1e3:g} ms plant steps")
    if not _is_number(value) or not math.isfinite(value) or not 0.0 <= value < MAX_LATENCY_S:
        raise LoopError(key, f"{key} must be {allowed}, got {value!r}")
    steps = value / PLANT_STEP_S
    if abs(steps - round(steps)) > 1e-6:
        raise LoopError(key, f"{key} must be {allowed}, got {value!r} ({steps:g} steps)")
    return float(value)


def round_latency(value_s: float) -> float:
    """A drawn latency as a run gets it: rounded to the plant step (a finite ``value_s``)."""
    return round(value_s / PLANT_STEP_S) * PLANT_STEP_S


def check_drawn_latency(key: str, low: float, high: float, shown: str) -> float:
    """A latency drawn from ``[low, high]`` lies in ``[0, MAX_LATENCY_S)`` once rounded to the
    plant step (:func:`round_latency`); its highest value as a run gets it, else
    :class:`LoopError` naming ``key`` (``shown``: the distribution as the user wrote it)."""
    allowed = f"must lie in [0, {MAX_LATENCY_S:g}) s over its whole support"
    if not (math.isfinite(low) and math.isfinite(high) and low >= 0.0 and high < MAX_LATENCY_S):
        raise LoopError(key, f"{key} {allowed}, got {shown}")
    highest = round_latency(high)
    if highest >= MAX_LATENCY_S:
        raise LoopError(key, f"{key} {allowed} once rounded to the {PLANT_STEP_S * 1e3:g} ms "
                        f"plant step: a draw of {high:g} s runs as {highest:g} s; got {shown}")
    return highest


def check_jitter(key: str, jitter: Jitter, latency_s: float = 0.0, shown: str | None = None) -> None:
    """A jitter distribution never below 0 s, and with the latency below :data:`MAX_LATENCY_S`
    (``shown``: the value as the user wrote it, for the message)."""
    shown = shown or str(jitter.to_dict())
    if jitter.kind not in JITTER_KINDS:
        raise LoopError(key, f"{key} must be a uniform or normal distribution, got {jitter.kind!r}")
    low, high = jitter.support
    if not low >= 0.0:
        raise LoopError(key, f"{key} must not reach below 0 s (a command cannot act before it "
                        f"is computed): its support starts at {low:g}; give uniform = [a, b] "
                        f"with a >= 0 or normal with clip = [0, ...], got {shown}")
    if not all(_is_number(v) and math.isfinite(v) for v in (jitter.a, jitter.b, low, high)):
        raise LoopError(key, f"{key} needs finite numbers, got {shown}")
    if jitter.kind == "uniform" and jitter.a > jitter.b or jitter.kind == "normal" and (
            jitter.b < 0.0 or jitter.low > jitter.high):
        raise LoopError(key, f"{key} needs low <= high and sd >= 0, got {shown}")
    if latency_s + high >= MAX_LATENCY_S:
        raise LoopError(key, f"latency plus {key} must stay below {MAX_LATENCY_S:g} s, got "
                        f"{latency_s:g} + up to {high:g}")


def check_channel(key: str, name: str, value: Any, *, noise: bool) -> float:
    """A noise standard deviation (finite, >= 0) or a bias (finite) of a known channel."""
    if name not in CHANNELS:
        raise LoopError(key, f"{key}: unknown channel {name!r}; allowed: {', '.join(CHANNELS)}")
    if not _is_number(value) or not math.isfinite(value) or (noise and value < 0.0):
        what = "a finite standard deviation >= 0" if noise else "a finite offset"
        raise LoopError(key, f"{key} must be {what} in the channel's unit, got {value!r}")
    return float(value)
