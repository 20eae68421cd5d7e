"""The shared helpers every layer uses: JSON-safe values and the one drag formula."""

import json
import math
from datetime import datetime, timezone

import numpy as np
import pandas as pd
import pytest

from drifteval._io import json_safe
from drifteval.vehicle.params import LC500
from drifteval.vehicle.single_track import drag_force


def test_json_safe_gives_strict_json_with_types_kept():
    t = datetime(2026, 12, 16, 5, 0, tzinfo=timezone.utc)
    value = {"a": np.float64(1.5), "b": np.int64(3), "c": np.bool_(True), "d": float("nan"),
             "e": -math.inf, "f": [np.float32(2.0), (None, "x")], "g": t,
             "h": pd.Timestamp(t), "i": pd.NaT, "j": {"k": np.nan}}
    out = json_safe(value)
    assert out == {"a": 1.5, "b": 3, "c": True, "d": None, "e": None, "f": [2.0, [None, "x"]],
                   "g": t.isoformat(), "h": t.isoformat(), "i": None, "j": {"k": None}}
    assert type(out["b"]) is int and type(out["c"]) is bool and type(out["a"]) is float
    json.dumps(out, allow_nan=False)  # raises on anything JSON does not have


@pytest.mark.parametrize("v", [0.0, 0.3, 1.0, 15.0, 25.0, 32.0])
def test_drag_force_host_and_jax_agree(v):
    # one formula; XLA's tanh may differ from numpy's in the last bit
    host = drag_force(LC500, v, np)
    traced = float(drag_force(LC500, np.float64(v)))
    assert host == pytest.approx(traced, rel=1e-15, abs=1e-12)
    assert host <= 0.0  # opposes motion
    if v > 0:
        assert host == -(LC500.drag_quad * v**2 + LC500.drag_roll * np.tanh(v))
