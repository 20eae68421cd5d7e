"""Atomic file writes (one writer for the store, the traces and the CLI's outputs) and JSON
values (one converter for trace metadata, ``--format json`` tables and query results, and
calibration records).

A file is written to ``.<name>.<pid>.tmp`` beside its target (the name cut short where the
whole would pass the file system's limit of 255 bytes), flushed and fsynced, then renamed over
the target (``os.replace``), so a reader or a crash never sees half a file; ``durable`` also
fsyncs the folder, so the rename itself survives a power cut. Errors are the OSError of the
failing call, with the temporary file removed.

JSON: :func:`json_safe` (stored metadata: a non-finite float is null) and :func:`json_exact`
(output: a non-finite float is ``"inf"``, ``"-inf"`` or ``"nan"``, null is SQL NULL) take every
value a DuckDB result or a pandas frame holds; see :func:`json_exact` for each type's form.
"""

from __future__ import annotations

import base64
import json
import math
import os
import uuid
from datetime import date, datetime, time, timedelta
from decimal import Decimal
from pathlib import Path
from typing import Any, BinaryIO, Callable

import numpy as np

NAME_MAX = 255  # bytes of one file name (Linux, macOS, Windows file systems)


def atomic_write(path: str | Path, write: Callable[[BinaryIO], object], *,
                 durable: bool = False) -> Path:
    """Write ``path`` by calling ``write(file)`` on a temporary file, then rename it into place."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(_tmp_name(path.name))
    try:
        with open(tmp, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    if durable:
        fsync_dir(path.parent)
    return path


def _tmp_name(name: str) -> str:
    """``.<name>.<pid>.tmp``, ``name`` cut short if the whole would pass :data:`NAME_MAX` bytes
    (a target name of up to 255 bytes must be writable, whatever the temporary name adds)."""
    suffix = f".{os.getpid()}.tmp"
    room = NAME_MAX - 1 - len(suffix)
    encoded = os.fsencode(name)
    if len(encoded) > room:
        name = os.fsdecode(encoded[:room]) if os.name != "nt" else name[:room]
    return f".{name}{suffix}"


def fsync_dir(path: Path) -> None:
    """fsync a folder (its entries: a rename in it); silently skipped where unsupported."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def json_safe(value: Any) -> Any:
    """``value`` as strict JSON has it, recursively (the forms of :func:`json_exact`), except
    that NaN and +-inf are None: the convention of stored metadata (a trace's metrics, a
    calibration trial's records), whose readers expect a number or nothing. Values of a type
    :func:`json_exact` does not list are returned unchanged."""
    return _json(value, _null_if_not_finite, None)


def json_exact(value: Any) -> Any:
    """``value`` as strict JSON has it, recursively, for output (``query --format json``): null
    only for a missing value (None, SQL NULL, pandas NA and NaT) and, so that no non-finite
    float passes for one, the strings ``"inf"``, ``"-inf"`` and ``"nan"`` for the non-finite
    floats and decimals. The other forms:

    - numpy scalars unwrapped (bools stay bools, integers ints); DECIMAL as a number (an int if
      it has no fraction);
    - lists, tuples, numpy arrays (a DuckDB LIST or ARRAY; a masked element is null) as arrays;
      dicts (STRUCT, MAP) as objects, a key that is not text as its JSON text;
    - BLOB (bytes) as base64 text (RFC 4648, padded);
    - UUID as its text; DATE, TIME, TIMESTAMP (with its zone if it has one) as ISO 8601 text;
      INTERVAL as an ISO 8601 duration (``P33DT4H0M0S``, ``-P1DT0H0M0.5S``; a pyarrow
      month-day-nano interval as ``P1M3DT14400S``);
    - anything else as its ``str()``."""
    return _json(value, _text_if_not_finite, str)


def _null_if_not_finite(x: float) -> Any:
    return x if math.isfinite(x) else None


def _text_if_not_finite(x: float) -> Any:
    if math.isfinite(x):
        return x
    return "nan" if math.isnan(x) else ("inf" if x > 0 else "-inf")


def _json(value: Any, not_finite: Callable[[float], Any], other: Callable[[Any], Any] | None):
    def convert(v: Any) -> Any:
        return _json(v, not_finite, other)

    if value is None or type(value).__name__ == "NAType":  # pandas.NA
        return None
    if isinstance(value, str):
        return value
    if isinstance(value, dict):
        return {_key(k, convert): convert(v) for k, v in value.items()}
    if isinstance(value, np.ndarray):
        return _array(np.ma.getdata(value), np.ma.getmaskarray(value), convert)
    if hasattr(value, "months") and hasattr(value, "nanoseconds"):  # pyarrow MonthDayNano
        return f"P{value.months}M{value.days}DT{_seconds(value.nanoseconds)}S"
    if isinstance(value, (list, tuple)):
        return [convert(v) for v in value]
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (np.datetime64, np.timedelta64)):  # before the integers: one of them
        if np.isnat(value):
            return None
        import pandas as pd

        return convert(pd.Timestamp(value) if isinstance(value, np.datetime64)
                       else pd.Timedelta(value))
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return not_finite(float(value))
    if isinstance(value, Decimal):
        if not value.is_finite():
            return not_finite(float("nan") if value.is_nan() else float(value))
        return int(value) if value.as_tuple().exponent >= 0 else float(value)
    if isinstance(value, (datetime, date, time)):
        return None if value != value else value.isoformat()  # NaT is the one unequal to itself
    if isinstance(value, timedelta):
        return None if value != value else _duration(value)
    if isinstance(value, uuid.UUID):
        return str(value)
    if isinstance(value, (bytes, bytearray, memoryview)):
        return base64.b64encode(bytes(value)).decode("ascii")
    return value if other is None else other(value)


def _key(key: Any, convert: Callable[[Any], Any]) -> str:
    if isinstance(key, str):
        return key
    value = convert(key)
    return value if isinstance(value, str) else json.dumps(value)


def _array(data: np.ndarray, mask: np.ndarray, convert: Callable[[Any], Any]) -> Any:
    if data.ndim == 0:
        return None if mask else convert(data[()])
    if data.ndim == 1:
        return [None if m else convert(v) for v, m in zip(data, mask)]
    return [_array(d, m, convert) for d, m in zip(data, mask)]


def _duration(value: timedelta) -> str:
    """ISO 8601 duration of ``value`` (a pandas Timedelta to the nanosecond)."""
    ns = getattr(value, "value", None)  # pandas.Timedelta: nanoseconds
    if not isinstance(ns, int):
        ns = ((value.days * 86_400 + value.seconds) * 1_000_000 + value.microseconds) * 1000
    sign, ns = ("-" if ns < 0 else ""), abs(ns)
    days, ns = divmod(ns, 86_400 * 10**9)
    hours, ns = divmod(ns, 3600 * 10**9)
    minutes, ns = divmod(ns, 60 * 10**9)
    return f"{sign}P{days}DT{hours}H{minutes}M{_seconds(ns)}S"


def _seconds(ns: int) -> str:
    """Nanoseconds as seconds, without trailing zeros: ``0``, ``0.5``, ``-1.000000001``."""
    whole, frac = divmod(abs(ns), 10**9)
    text = f"{whole}.{frac:09d}".rstrip("0").rstrip(".")
    return f"-{text}" if ns < 0 else text
