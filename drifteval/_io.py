"""Atomic file writes (one writer for the store, the traces and the CLI's outputs) and JSON-safe
values (one converter for trace metadata, ``--format json`` tables and calibration records).

A file is written to ``.<name>.<pid>.tmp`` beside its target, flushed and fsynced, then renamed
over the target (``os.replace``), so a reader or a crash never sees half a file; ``durable``
also fsyncs the folder, so the rename itself survives a power cut. Errors are the OSError of
the failing call, with the temporary file removed.
"""

from __future__ import annotations

import math
import os
from datetime import datetime
from pathlib import Path
from typing import Any, BinaryIO, Callable

import numpy as np


def atomic_write(path: str | Path, write: Callable[[BinaryIO], object], *,
                 durable: bool = False) -> Path:  # fmt: skip
    """Write ``path`` by calling ``write(file)`` on a temporary file, then rename it into place."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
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
    """``value`` as strict JSON has it, recursively through dicts, lists and tuples: numpy
    scalars unwrapped (bools stay bools, integers ints), NaN and +-inf as None, times (datetime,
    pandas Timestamp) as ISO 8601 text and NaT as None; anything else unchanged."""
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, datetime):
        return None if value != value else value.isoformat()  # NaT is the one unequal to itself
    return value
