"""What the ESC baseline's host step (:mod:`drifteval.control.esc`) and its device step
(:mod:`drifteval.control.esc_jax`) share: the gains, their declared options, the order of the
trace diagnostics and the wheel indices.

Both steps import this module and neither imports the other at module level, so the host
controller can hand itself to the device step without an import circle.
"""

from __future__ import annotations

from dataclasses import dataclass

from drifteval.control import options
from drifteval.control.options import OptionError

# Trace diagnostics, in this order (info keys are stable).
INFO_KEYS = (
    "esc_active",  # 1 while the ESC intervenes
    "esc_mode",  # +1 oversteer, -1 understeer, 0 idle
    "esc_wheel",  # braked wheel 0..3 = fl, fr, rl, rr; -1 none
    "esc_r_intended_radps",
    "esc_yaw_err_radps",  # measured minus intended
    "lk_delta_ff_rad",
    "lk_delta_fb_rad",
    "lk_lookahead_err_m",
    "cc_force_N",  # cruise-control force demand at the wheels (before the ESC filter)
)
FL, FR, RL, RR = range(4)


@dataclass(frozen=True)
class ESCGains:
    """LK-CC and ESC gains; each names its source."""

    x_la_m: float = 14.2  # lookahead distance; Kapania & Gerdes, Wolverine controllers.py
    k_lk_radpm: float = 0.0538  # lookahead gain; same
    k_speed_Npmps: float = 3000.0  # speed gain; same (their range: 3000-6000 N/(m/s))
    a_max_mps2: float = 2.0  # ACC acceleration limit; ISO 15622
    a_min_mps2: float = -3.5  # ACC deceleration limit; ISO 15622
    yaw_threshold_radps: float = 0.1  # paper Sec. VI
    # Brake torque per rad/s of yaw rate error: 0.3 rad/s of error saturates a front wheel
    # (2250 N m); estimate (the paper gives no gain).
    k_esc_Nm_per_radps: float = 7500.0
    # Engine torque rises at most this fast, so after an engine cut it comes back gradually
    # (production ESCs release their engine intervention over a ramp; without one the
    # 0.1 rad/s threshold toggles the engine between 0 and full cruise torque every 20 ms).
    # 2 kN m/s at the wheels: estimate; inf = the paper-literal instant restore.
    engine_restore_Nm_per_s: float = 2000.0
    # Hysteresis: once intervening, stop only below this error. None (default, as the paper):
    # the entry threshold.
    yaw_exit_threshold_radps: float | None = None
    # Feedforward variants (see :mod:`drifteval.control.esc`): invert the brush tyre at the
    # nominal friction (Kapania's force-to-slip tables) instead of linear tyres; add the
    # predicted steady-state sideslip to the lookahead heading.
    brush_feedforward: bool = True
    sideslip_feedforward: bool = True
    ff_max_utilisation: float = 0.98  # cap on |Fy| / (mu Fz) in the inversion

    def __post_init__(self) -> None:
        for option in OPTIONS:  # the one declaration of types and ranges (OPTIONS below)
            object.__setattr__(self, option.name, option.check(getattr(self, option.name)))
        exit_ = self.yaw_exit_threshold_radps
        if exit_ is not None and not exit_ <= self.yaw_threshold_radps:
            raise OptionError("yaw_exit_threshold_radps", f"must be in [0, yaw_threshold_radps "
                              f"= {self.yaw_threshold_radps:g}], got {exit_!r}")


_NONNEG = {"low": 0.0}
OPTIONS = options.from_dataclass(ESCGains, {
    "x_la_m": {"low": 0.0, "high": 100.0}, "k_lk_radpm": _NONNEG, "k_speed_Npmps": _NONNEG,
    "a_max_mps2": {"low": 0.0, "high": 20.0}, "a_min_mps2": {"low": -20.0, "high": 0.0},
    "yaw_threshold_radps": _NONNEG, "k_esc_Nm_per_radps": _NONNEG,
    "engine_restore_Nm_per_s": {"low": 0.0, "low_open": True, "inf_ok": True},
    "yaw_exit_threshold_radps": _NONNEG, "brush_feedforward": {}, "sideslip_feedforward": {},
    "ff_max_utilisation": {"low": 0.0, "high": 1.0, "low_open": True, "high_open": True},
})
"""The ESC's options (:mod:`drifteval.control.options`), from :class:`ESCGains`."""
