"""Controllers by name, imported lazily (the MPC pulls in OSQP and compiles JAX functions).

``CONTROLLERS`` maps a name to ``"module:factory"``; a factory is
``factory(scenario, *, params=..., **options) -> Controller``. Adding a controller is one line.
"""

from __future__ import annotations

import importlib
from typing import Any

from drifteval.control.base import Controller

CONTROLLERS: dict[str, str] = {
    "esc": "drifteval.control.esc:make_esc",
    "mpc": "drifteval.control.mpc:make_mpc",
}


def make_controller(name: str, scenario: Any, **options: Any) -> Controller:
    """Build controller ``name`` for ``scenario``; ``options`` go to its factory (e.g. ``params``,
    gains). An unknown name is a ``ValueError`` listing the known ones."""
    if name not in CONTROLLERS:
        raise ValueError(f"controller must be one of {', '.join(CONTROLLERS)}, got {name!r}")
    module_name, factory_name = CONTROLLERS[name].split(":")
    factory = getattr(importlib.import_module(module_name), factory_name)
    return factory(scenario, **options)
