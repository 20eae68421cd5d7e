"""The one form of a deprecation: optuna's message ("`OLD` is deprecated since drifteval X and
will be removed in Y; use `NEW` instead."), as a :class:`DeprecationWarning` that points at the
caller, and a module ``__getattr__`` that serves a module's former names with it. A name
deprecated here works for one more release, then goes (CHANGELOG.md lists them).

A leaf module (it imports nothing of drifteval), so every layer may use it.
"""

from __future__ import annotations

import warnings
from typing import Any, Callable

SINCE, REMOVED_IN = "0.1.0", "0.2.0"


def deprecation_message(old: str, new: str) -> str:
    """``"`OLD` is deprecated since drifteval 0.1.0 and will be removed in 0.2.0; use `NEW`
    instead."``"""
    return (f"`{old}` is deprecated since drifteval {SINCE} and will be removed in "
            f"{REMOVED_IN}; use `{new}` instead.")


def warn_deprecated(old: str, new: str, *, stacklevel: int = 3) -> None:
    """Warn that ``old`` is deprecated for ``new`` (``stacklevel`` 3: the caller of the
    function that calls this)."""
    warnings.warn(deprecation_message(old, new), DeprecationWarning, stacklevel=stacklevel)


def former_names(module: str, names: dict[str, tuple[str, Callable[[], Any]]]
                 ) -> Callable[[str], Any]:
    """A module ``__getattr__`` for ``module``'s former names: ``{old: (new, value of new)}``;
    reading ``old`` warns (:func:`warn_deprecated`) and gives the new name's value, any other
    missing name is an :class:`AttributeError` as usual."""

    def __getattr__(name: str) -> Any:
        if name not in names:
            raise AttributeError(f"module {module!r} has no attribute {name!r}")
        new, value = names[name]
        warn_deprecated(f"{module}.{name}", f"{module}.{new}" if "." not in new else new)
        return value()

    return __getattr__
