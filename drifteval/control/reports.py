"""What a controller reports, in its own namespace: the run-row columns of ``summary()`` and the
trace columns of ``step()``'s ``info``.

A controller's **namespace** is its ``namespace`` attribute (a lower-case word of letters and
digits, at most 16 characters, or a tuple of such words), :data:`DEFAULT_NAMESPACE` (``ctl``)
if it declares none. A key ``k`` it reports becomes the column ``<namespace>_<k>`` (the first
word's), or ``k`` itself when it already starts with ``<word>_`` for one of its words. The
built-ins declare ``"mpc"`` and ``("esc", "lk", "cc")`` and name their keys so
(``mpc_solve_ms_median``, ``esc_intervention_time_s``, the lane keeper's ``lk_delta_ff_rad``),
so their columns keep the names they always had (no alias table); a plugin without a
declaration reporting ``{"gain": 2.0}`` gets the column ``ctl_gain``.

No harness column starts with a namespace a controller may use (:data:`RESERVED` lists the first
words of the harness's row and trace columns, ``tests/test_namespaces.py`` checks it against the
columns a run really has), so a controller can never replace a harness column: a plugin
reporting ``{"max_abs_lat_err_m": 0.001}`` gets the column ``ctl_max_abs_lat_err_m`` beside the
harness's real ``max_abs_lat_err_m``.

Checked once per run (:func:`summary_columns`, :func:`trace_columns`); a key that is not a
string of letters, digits and ``_``, a column longer than :data:`MAX_COLUMN_CHARS`, two keys
naming one column (DuckDB's names ignore case), or a value that is not a number or a string
(``summary``) or a number (``info``) raises :class:`ReportError` naming the controller and the
key, and the closed loop stores the run as ``error`` with that message. That a key keeps its
type from run to run is the store's to check (:meth:`drifteval.campaign.store.CampaignStore.write_result`).
"""

from __future__ import annotations

import re
from typing import Any

import numpy as np

DEFAULT_NAMESPACE = "ctl"
MAX_COLUMN_CHARS = 64
_NAMESPACE = re.compile(r"[a-z][a-z0-9]{0,15}")
_KEY = re.compile(r"[A-Za-z0-9_]+")
# The first words (before the first "_", lower-cased) of every column the harness writes: run
# rows (configuration, patches, metrics, status, provenance, the car, the other car, the loop,
# design points, grid points) and traces (states, inputs, frictions, the loop's commands and
# measurements, the other car). "patch<j>" is matched apart.
RESERVED = frozenset("""
    aborted arm base batch belief beta campaign clearance cmd collided controller delta departed design
    dfz distance dphi drifteval duckdb e error failure git grid host ice jax jaxlib lat loop margin
    max mean meas message min mu numpy omega osqp other psi pyarrow python r road run s scenario scipy seed sim
    sample source spec started status t tau theta v vehicle vx vy wall worker x y
""".split())


class ReportError(ValueError):
    """A key or value a controller reported that cannot be stored; names the controller and
    the key."""


def controller_name(ctrl: Any) -> str:
    name = getattr(ctrl, "name", None)
    return name if isinstance(name, str) and name else type(ctrl).__name__


def namespaces_of(ctrl: Any) -> tuple[str, ...]:
    """The namespaces of ``ctrl``: its ``namespace``, a word or a tuple of words (keys with any
    of their prefixes keep their names, the others get the first's), :data:`DEFAULT_NAMESPACE`
    if it declares none; :class:`ReportError` for one that is not allowed."""
    declared = getattr(ctrl, "namespace", None)
    if declared is None:
        return (DEFAULT_NAMESPACE,)
    words = tuple(declared) if isinstance(declared, (tuple, list)) and declared else (declared,)
    return tuple(_checked_namespace(ctrl, ns) for ns in words)


def _checked_namespace(ctrl: Any, ns: Any) -> str:
    if not isinstance(ns, str) or not _NAMESPACE.fullmatch(ns):
        raise ReportError(f"controller {controller_name(ctrl)!r}: namespace {ns!r} is not a "
                          f"lower-case word of letters and digits (at most 16 characters, "
                          f"starting with a letter)")
    if reserved(ns):
        raise ReportError(f"controller {controller_name(ctrl)!r}: namespace {ns!r} is taken by "
                          f"the harness's own columns; choose another (default "
                          f"{DEFAULT_NAMESPACE!r})")
    return ns


def reserved(word: str) -> bool:
    """Whether harness columns start with ``word + "_"``."""
    word = word.lower()
    return word in RESERVED or re.fullmatch(r"patch[0-9]+", word) is not None


def column_names(ctrl: Any, keys, what: str) -> dict[Any, str]:
    """Each of ``keys`` (as reported by ``ctrl``'s ``what``, e.g. ``"summary key"``) -> its
    column; :class:`ReportError` for an invalid key or two keys of one column."""
    prefixes = tuple(ns + "_" for ns in namespaces_of(ctrl))
    out: dict[Any, str] = {}
    seen: dict[str, Any] = {}
    for key in keys:
        if not isinstance(key, str) or not _KEY.fullmatch(key):
            raise _error(ctrl, what, key, "is not a valid column name (letters, digits and _ "
                                          "only)")
        kept = any(key.startswith(p) and len(key) > len(p) for p in prefixes)
        column = key if kept else prefixes[0] + key
        if len(column) > MAX_COLUMN_CHARS:
            raise _error(ctrl, what, key, f"makes the column {column[:20]}... of {len(column)} "
                                          f"characters (at most {MAX_COLUMN_CHARS})")
        if column.lower() in seen:
            raise _error(ctrl, what, key, f"names the column {column!r} as the key "
                                          f"{seen[column.lower()]!r} does (column names ignore "
                                          f"case)")
        seen[column.lower()] = key
        out[key] = column
    return out


def summary_columns(ctrl: Any, summary: Any) -> dict[str, float | str]:
    """``ctrl.summary(...)``'s dict as row columns: numbers (bools and numpy scalars included)
    as floats, strings as they are; :class:`ReportError` for anything else."""
    if not isinstance(summary, dict):
        raise ReportError(f"controller {controller_name(ctrl)!r}: summary() returned "
                          f"{type(summary).__name__}, not a dict of numbers and strings")
    names = column_names(ctrl, summary, "summary key")
    return {names[key]: _summary_value(ctrl, key, value) for key, value in summary.items()}


def trace_columns(ctrl: Any, columns: dict[str, Any]) -> dict[str, np.ndarray]:
    """The controller's info columns (key -> the values of every trace row) renamed into its
    namespace, as float arrays; :class:`ReportError` for a key or a value that cannot be."""
    names = column_names(ctrl, columns, "info key")
    out = {}
    for key, values in columns.items():
        if isinstance(values, np.ndarray) and values.dtype.kind in "biuf":
            out[names[key]] = values.astype(float, copy=False)
            continue
        try:
            if {type(v) for v in values} <= _PLAIN_NUMBERS:
                out[names[key]] = np.array(values, dtype=float)
            else:
                out[names[key]] = np.array([_number(v) for v in values], dtype=float)
        except (TypeError, ValueError, OverflowError):
            bad = next(v for v in values if not _is_number(v))
            raise _error(ctrl, "info key", key, f"has the value {_short(bad)} of type "
                                                f"{type(bad).__name__}; info values are "
                                                f"numbers") from None
    return out


_PLAIN_NUMBERS = {float, int, bool, np.float64, np.float32, np.int64, np.int32, np.bool_}


def _summary_value(ctrl: Any, key: str, value: Any) -> float | str:
    if isinstance(value, str):
        try:
            value.encode("utf-8")
        except UnicodeEncodeError:
            raise _error(ctrl, "summary key", key, "has a string that is not valid UTF-8") from None
        return value
    if _is_number(value):
        return _number(value)
    raise _error(ctrl, "summary key", key, f"has the value {_short(value)} of type "
                                           f"{type(value).__name__}; summary values are numbers "
                                           f"or strings")


def _is_number(value: Any) -> bool:
    if isinstance(value, (bool, int, float, np.bool_, np.integer, np.floating)):
        try:
            float(value)
        except OverflowError:
            return False
        return True
    return np.ndim(value) == 0 and getattr(value, "dtype", None) is not None and \
        np.dtype(value.dtype).kind in "biuf"  # a 0-d array (numpy, JAX)


def _number(value: Any) -> float:
    if not _is_number(value):
        raise TypeError(type(value).__name__)
    return float(value)


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _error(ctrl: Any, what: str, key: Any, why: str) -> ReportError:
    shown = key if not isinstance(key, str) or len(key) <= 60 else key[:57] + "..."
    return ReportError(f"controller {controller_name(ctrl)!r}: {what} {shown!r} {why}")

