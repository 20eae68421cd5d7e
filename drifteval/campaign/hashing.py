"""Content hashes of configurations (a leaf module: spec, expansion and store all use it).

The canonical JSON has sorted keys, no whitespace, every number as a float (``25`` ==
``25.0``) and an infinite value as the string ``"inf"`` / ``"-inf"`` (documented values such
as ``engine_restore_Nm_per_s = inf``, "no ramp", must hash); NaN is refused (validation never
lets one through).
"""

from __future__ import annotations

import hashlib
import json
import math
from typing import Any

import numpy as np

RUN_ID_HEX = 16  # run ids: the first 16 hex digits of the configuration's SHA-256


def canonical_json(value: Any) -> str:
    return json.dumps(_floats(value), sort_keys=True, separators=(",", ":"), allow_nan=False)


def canonical_hash(value: Any) -> str:
    return hashlib.sha256(canonical_json(value).encode()).hexdigest()


def _floats(value: Any) -> Any:
    if isinstance(value, (bool, np.bool_)) or value is None or isinstance(value, str):
        return bool(value) if isinstance(value, np.bool_) else value
    if isinstance(value, (int, float, np.integer, np.floating)):
        value = float(value)
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return value
    if isinstance(value, dict):
        return {str(k): _floats(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_floats(v) for v in value]
    raise TypeError(f"not JSON data: {value!r}")
