"""Vehicle parameters of an AWD Lexus LC 500-like car (the paper's simulated vehicle).

Field names follow the paper's symbols where it has one (eq. (1)): ``m, I_z, a, b, h_cg, K, I_wf,
I_wr, R_f, R_r, C_f, C_r, f_eng``. SI units throughout. Each default names its source; "estimate"
means no public source gives the number and it was chosen to be plausible for the car.

``I_wf``/``I_wr`` and ``C_f``/``C_r`` are per AXLE (as in the single-track model); the
double-track plant gives each wheel half.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from typing import Any

from drifteval._pytree import pytree_dataclass

G = 9.81  # m/s^2
VEHICLE_HASH_HEX = 12


class VehicleParamError(ValueError):
    """A vehicle field with a bad value; ``field`` names it, the text says what is allowed."""

    def __init__(self, field: str, message: str) -> None:
        self.field = field
        super().__init__(f"vehicle {field} {message}")


@pytree_dataclass
class VehicleParams:
    m: float = 2048.0  # kg; Djeumou et al. 2024, Table 4 (LC 500)
    I_z: float = 3675.0  # kg m^2; same
    a: float = 1.345  # m, CoM to front axle; same
    b: float = 1.522  # m, CoM to rear axle; same (wheelbase 2.867 m, LC 500 spec 2870 mm)
    h_cg: float = 0.48  # m; estimate
    K: float = 10.0  # 1/s, load-transfer rate (time constant 0.1 s); DDL parameter files
    K_lat: float = 10.0  # 1/s, lateral load-transfer rate (plant only); estimate, as K
    I_wf: float = 3.0  # kg m^2 per front axle; estimate (Djeumou et al. give ~6 for the rear)
    I_wr: float = 6.0  # kg m^2 per rear axle; Djeumou et al. 2024
    R_f: float = 0.368  # m; Djeumou et al. 2024, Table 4
    R_r: float = 0.368  # m; same
    # Cornering/slip stiffness per axle on snow: C = c1 * Fz_static with c1 = 8 (front) and
    # 13 (rear) 1/rad, the ice-snow values in the DDL parameter files (vehicle_params_gti.yaml),
    # scaled to the LC's static axle loads (10.67 kN, 9.43 kN).
    C_f: float = 85_000.0  # N/rad
    C_r: float = 122_000.0  # N/rad
    f_eng: float = 0.4  # engine torque share to the front axle; paper section II
    drag_quad: float = 0.45  # N s^2/m^2 (0.5 rho cd A ~ 0.5*1.2*0.33*2.3); estimate
    drag_roll: float = 300.0  # N rolling resistance (~1.5% of weight); estimate
    track_m: float = 1.63  # m; estimate (LC 500 front/rear track 1.63/1.65 m)
    roll_share_front: float = 0.55  # front share of lateral load transfer (plant only); estimate
    body_length_m: float = 4.76  # m; Lexus LC 500 spec
    body_width_m: float = 1.92  # m; same
    # Actuator limits.
    delta_max: float = 0.52  # rad; Djeumou et al. 2024, App. A.5
    delta_rate_max: float = 0.9  # rad/s; same (used by the ESC's steering and reported)
    tau_eng_max: float = 4000.0  # N m at the wheels, total; estimate (471 hp, 540 N m engine)
    tau_brake_f_max: float = 4500.0  # N m per front axle (magnitude); estimate
    tau_brake_r_max: float = 3000.0  # N m per rear axle (magnitude); estimate
    omega_max: float = 100.0  # rad/s wheel speed limit (36.8 m/s at the tread); estimate
    # Actuator dynamics between the command and the plant input (drifteval.sim.loop), ideal by
    # default: the input follows the command at once. A first-order lag per actuator (time
    # constant, 0 = none) and a steering rate limit (inf = unlimited; a spec leaves it out for
    # that). Real EPS steering: a rate of about 0.9 rad/s at the road wheels (Djeumou et al.
    # 2024, App. A.5) and a lag of some 50-100 ms; brake and drive torques some 50-150 ms.
    steer_tau_s: float = 0.0  # s, steering lag
    torque_tau_s: float = 0.0  # s, engine and brake torque lag
    steer_rate_limit_radps: float = math.inf  # rad/s, applied steering rate
    # Numerical regularisation (not physics): slip ratio and slip angle divide by the wheel's
    # longitudinal speed, floored here (docs/design.md, "Zero slip and low speed"); zero-slip
    # smoothing of sigma.
    v_floor: float = 2.0  # m/s
    sigma_eps: float = 1e-6

    @property
    def L(self) -> float:
        return self.a + self.b

    @property
    def Fz_front_static(self) -> float:
        return self.m * G * self.b / self.L

    @property
    def Fz_rear_static(self) -> float:
        return self.m * G * self.a / self.L

    @property
    def K_us(self) -> float:
        """Understeer gradient, rad/(m/s^2): K_us = m/L (b/C_f - a/C_r) (textbook)."""
        return self.m / self.L * (self.b / self.C_f - self.a / self.C_r)

    def replace(self, **changes) -> "VehicleParams":
        unknown = sorted(set(changes) - set(FIELDS))
        if unknown:
            raise VehicleParamError(unknown[0], f"is not a vehicle field; allowed: {', '.join(FIELDS)}")
        return dataclasses.replace(self, **changes)

    def validate(self) -> "VehicleParams":
        """Check every field against :data:`BOUNDS` (finite, physically valid); returns self."""
        for name in FIELDS:
            value = getattr(self, name)
            if name == "steer_rate_limit_radps" and value == math.inf:
                continue  # the default, unlimited (a given limit must be finite)
            check_field(name, value)
        if not self.body_length_m > self.a + self.b:
            raise VehicleParamError("body_length_m", f"must exceed the wheelbase a + b = "
                                    f"{self.a + self.b:g} m, got {self.body_length_m:g}")
        return self

    @property
    def ideal_actuators(self) -> bool:
        """Whether the plant input follows the command at once (no lag, no rate limit)."""
        return (self.steer_tau_s == 0.0 and self.torque_tau_s == 0.0
                and math.isinf(self.steer_rate_limit_radps))

    def to_dict(self) -> dict[str, float]:
        """Every field, but the actuator fields only where they differ from ideal (so a car
        described before they existed keeps its JSON, its hash and its runs' ids)."""
        return {name: float(getattr(self, name)) for name in FIELDS
                if not (name in ACTUATOR_FIELDS and getattr(self, name) == IDEAL_ACTUATORS[name])}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "VehicleParams":
        unknown = sorted(set(data) - set(FIELDS))
        if unknown:
            raise VehicleParamError(unknown[0], f"is not a vehicle field; allowed: {', '.join(FIELDS)}")
        return cls(**{k: float(v) for k, v in data.items()}).validate()

    def hash(self) -> str:
        """Short content hash of every field (the row's ``vehicle_hash``)."""
        text = json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()[:VEHICLE_HASH_HEX]


FIELDS: tuple[str, ...] = tuple(f.name for f in dataclasses.fields(VehicleParams))
ACTUATOR_FIELDS = ("steer_tau_s", "torque_tau_s", "steer_rate_limit_radps")
IDEAL_ACTUATORS = {name: getattr(VehicleParams(), name) for name in ACTUATOR_FIELDS}

# Physical range of each field: (low, high, low_inclusive). Positive quantities (masses,
# inertias, lengths, stiffnesses, limits) must be > 0; the drag terms may be 0; shares lie in
# [0, 1] (f_eng = 0 is a rear-wheel drive, 1 a front-wheel drive; both are real cars). Upper
# bounds only where the model breaks (a steering limit of pi/2 makes tan(delta) infinite).
_POS = (0.0, math.inf, False)
BOUNDS: dict[str, tuple[float, float, bool]] = {name: _POS for name in FIELDS}
BOUNDS.update({
    "drag_quad": (0.0, math.inf, True), "drag_roll": (0.0, math.inf, True),
    "f_eng": (0.0, 1.0, True), "roll_share_front": (0.0, 1.0, True),
    "delta_max": (0.0, 1.5, False),
    "steer_tau_s": (0.0, 10.0, True), "torque_tau_s": (0.0, 10.0, True),
})


def bounds_text(name: str) -> str:
    low, high, inclusive = BOUNDS[name]
    left = f">= {low:g}" if inclusive else f"> {low:g}"
    return left if math.isinf(high) else f"in {'[' if inclusive else '('}{low:g}, {high:g}]"


def check_field(name: str, value: Any) -> float:
    """``value`` as a float if it is a valid ``name``; :class:`VehicleParamError` otherwise."""
    if name not in BOUNDS:
        raise VehicleParamError(name, f"is not a vehicle field; allowed: {', '.join(FIELDS)}")
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise VehicleParamError(name, f"must be a number, got {value!r}")
    if not math.isfinite(value):
        raise VehicleParamError(name, f"must be finite, got {value!r}")
    low, high, inclusive = BOUNDS[name]
    if not ((value >= low if inclusive else value > low) and value <= high):
        raise VehicleParamError(name, f"must be {bounds_text(name)}, got {value:g}")
    return float(value)


LC500 = VehicleParams()
# The car of the calibration against the paper's single runs (drifteval calibrate;
# campaigns/calibration-lc500-paper.toml, optuna TPE, 40 trials, best trial 38; the S2 patch
# lengths, ESC gains and MPC weights of that trial are campaign data, in
# campaigns/paper-table1-lc500-paper.toml). Every other field is LC500's.
LC500_PAPER = LC500.replace(
    C_f=124_300.0,  # N/rad; calibration, chosen in 60-130 kN/rad (c1 = 11.7 1/rad at 10.67 kN)
    C_r=118_200.0,  # N/rad; calibration, chosen in 80-160 kN/rad (c1 = 12.5 1/rad at 9.43 kN)
    I_wf=5.39,  # kg m^2 per front axle; calibration, chosen in 1.5-6 kg m^2
)
# Named parameter sets a spec (``[vehicle] preset``) or the CLI (``--vehicle-preset``) selects.
PRESETS: dict[str, VehicleParams] = {"lc500": LC500, "lc500-paper": LC500_PAPER}
DEFAULT_PRESET = "lc500"


def preset(name: str) -> VehicleParams:
    if name not in PRESETS:
        raise VehicleParamError("preset", f"must be one of {', '.join(PRESETS)}, got {name!r}")
    return PRESETS[name]
