"""Frozen dataclasses that are JAX PyTrees (numbers are leaves, fields marked static are not).

Follows mjx/_src/dataclasses.py: a parameter object can be passed straight into a jitted
function, and a change of a number does not retrace, while a change of a static field does.

A class is registered with JAX when JAX is configured (:func:`drifteval._jax.configure_jax`,
at the first use of JAX by drifteval), or at once if JAX is imported already: so the parameter
classes can be imported, read and written without importing JAX.
"""

from __future__ import annotations

import dataclasses
import math
import sys
from typing import Any

import numpy as np

from drifteval._jax import configure_jax, jax, on_configure

_PENDING: list[tuple[type, list[str], list[str]]] = []  # classes to register once JAX is there
_REGISTERED = False


def static_field(default: Any = dataclasses.MISSING, **kwargs: Any) -> Any:
    """A field that is part of the tree structure (hashable, compared on retrace), not a leaf."""
    return dataclasses.field(default=default, metadata={"static": True}, **kwargs)


def pytree_dataclass(cls: type) -> type:
    """Make ``cls`` a frozen dataclass registered as a PyTree."""
    cls = dataclasses.dataclass(frozen=True)(cls)
    fields = dataclasses.fields(cls)
    meta = [f.name for f in fields if f.metadata.get("static", False)]
    data = [f.name for f in fields if not f.metadata.get("static", False)]
    _PENDING.append((cls, data, meta))
    if _REGISTERED or "jax" in sys.modules:  # JAX is there already: register now
        configure_jax()
        register_pending()
    return cls


def register_pending() -> None:
    """Register every pytree dataclass defined so far with JAX (once JAX is configured)."""
    global _REGISTERED
    _REGISTERED = True
    while _PENDING:
        cls, data, meta = _PENDING.pop(0)
        jax.tree_util.register_dataclass(cls, data_fields=data, meta_fields=meta)


on_configure(register_pending)


# -- one flat vector per pytree: what a jitted call of the hot loops takes --------------------------


def pack(tree) -> tuple[np.ndarray, tuple]:
    """A pytree of float arrays as one flat vector and its (hashable) layout: one argument to
    dispatch instead of dozens of leaves (each costs the jitted call about half a microsecond)."""
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    arrays = [np.asarray(leaf, dtype=np.float64) for leaf in leaves]
    flat = np.concatenate([a.ravel() for a in arrays]) if arrays else np.zeros(0)
    return flat, (treedef, tuple(a.shape for a in arrays))


def unpack(flat, layout):
    treedef, shapes = layout
    return jax.tree_util.tree_unflatten(treedef, slices(flat, shapes))


def slices(flat, shapes) -> list:
    leaves, i = [], 0
    for shape in shapes:
        n = math.prod(shape)
        leaves.append(flat[i : i + n].reshape(shape))
        i += n
    return leaves


# XLA:CPU runs a compiled program on the calling thread only if it is "sequential": at most 8
# thunks, or every buffer it touches at most 512 bytes (ThunkExecutor's execute_sequential_*
# thresholds, compile-time constants of xla::cpu::CpuExecutable; no flag sets them). Anything
# else goes to XLA's intra-op thread pool and the caller waits, whatever
# jax_cpu_enable_async_dispatch says. The per-period program of one car touches only small
# buffers once its data arrives in chunks of at most 64 doubles (and its results leave in two
# vectors, for S3's two cars): it then runs inline (measured:
# the caller's CPU time equals the call's wall time, no involuntary context switches; before,
# two thirds of the call ran on the pool thread), with the same bits.
SMALL_DOUBLES = 64


def pack_small(tree) -> tuple[tuple[np.ndarray, ...], tuple]:
    """:func:`pack` into several flat vectors of at most :data:`SMALL_DOUBLES` each (a leaf
    never straddles two; a larger leaf gets a vector of its own) and their layout."""
    flat, (treedef, shapes) = pack(tree)
    groups: list[list[tuple]] = [[]]
    sizes = [0]
    for shape in shapes:
        n = math.prod(shape)
        if groups[-1] and sizes[-1] + n > SMALL_DOUBLES:
            groups.append([])
            sizes.append(0)
        groups[-1].append(shape)
        sizes[-1] += n
    flats = tuple(np.split(flat, np.cumsum(sizes)[:-1]))
    return flats, (treedef, tuple(tuple(g) for g in groups))


def unpack_small(flats, layout):
    treedef, shapes = layout
    leaves = [leaf for flat, group in zip(flats, shapes) for leaf in slices(flat, group)]
    return jax.tree_util.tree_unflatten(treedef, leaves)
