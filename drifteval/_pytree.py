"""Frozen dataclasses that are JAX PyTrees (numbers are leaves, fields marked static are not).

Follows mjx/_src/dataclasses.py: a parameter object can be passed straight into a jitted
function, and a change of a number does not retrace, while a change of a static field does.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax


def static_field(default: Any = dataclasses.MISSING, **kwargs: Any) -> Any:
    """A field that is part of the tree structure (hashable, compared on retrace), not a leaf."""
    return dataclasses.field(default=default, metadata={"static": True}, **kwargs)


def pytree_dataclass(cls: type) -> type:
    """Make ``cls`` a frozen dataclass registered as a PyTree."""
    cls = dataclasses.dataclass(frozen=True)(cls)
    fields = dataclasses.fields(cls)
    meta = [f.name for f in fields if f.metadata.get("static", False)]
    data = [f.name for f in fields if not f.metadata.get("static", False)]
    return jax.tree_util.register_dataclass(cls, data_fields=data, meta_fields=meta)
