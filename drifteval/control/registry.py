"""Where controllers come from: built-in names, installed plugins, import paths.

A controller reference (in a spec's ``[grid] controller`` / ``[arms.X] controller``, in
``drifteval simulate --controller``, in a run row's ``controller`` column) is one of

- a built-in name: ``mpc``, ``esc`` (:data:`BUILTIN`);
- a name an installed package registers in the entry-point group ``drifteval.controllers``
  (``[project.entry-points."drifteval.controllers"] mylk = "mypkg.lk:make_controller"``);
- a name registered at run time with :func:`register` (``register("mylk",
  "mypkg.lk:make_controller")``), in this process and the workers its campaigns start
  (a pool hands its workers :func:`registered` and they :func:`adopt` it);
- an import path ``"package.module:factory"`` (the module must be importable in the workers:
  installed, or on ``PYTHONPATH``).

The factory is ``factory(scenario, **options) -> Controller`` (the protocol of
:mod:`drifteval.control.base`). It may declare its options as ``factory.options`` (a tuple of
:class:`drifteval.control.options.Option`); otherwise they come from its signature. Its
``relative_cost`` attribute (default 1) orders a campaign's runs, longest first. Everything is
imported lazily: the MPC pulls in OSQP and compiles JAX functions.

An import path is code the spec's author chose, like a Makefile's commands: importing it runs
it. So only a launch imports it (:func:`drifteval.campaign.spec.check_code`); commands that only
read a spec or a results folder leave it alone (:attr:`ControllerInfo.is_import_path`), and
inside :func:`no_import_paths` any attempt raises :class:`CodeNotLoaded` instead. Built-ins and
installed entry points are code the user installed, imported as needed.
"""

from __future__ import annotations

import importlib
import re
from collections.abc import MutableMapping
from contextlib import contextmanager
from contextvars import ContextVar
from dataclasses import dataclass
from functools import lru_cache
from importlib import metadata
from typing import Any, Iterator

from drifteval._deprecation import warn_deprecated
from drifteval.control.base import Controller
from drifteval.control.options import Option, OptionError, check_all, from_signature

BUILTIN: dict[str, str] = {
    "esc": "drifteval.control.esc:make_esc",
    "mpc": "drifteval.control.mpc:make_mpc",
}
# What the built-in names mean. BUILTIN stays writable for one release (deprecated: plugins go
# through register()); a name written into it at run time differs from this copy, so it
# resolves as a plugin, not as a built-in.
_BUILTIN_TARGETS = dict(BUILTIN)
_REGISTERED: dict[str, str] = {}  # register()'s plugins: name -> "module:factory"
_BUILTIN_DOCS = {
    "esc": "Baseline (paper Sec. VI): lane keeping and cruise control with an ESC yaw-rate filter.",
    "mpc": "Drift-capable nonlinear MPC (paper Sec. III): real-time SQP over OSQP, JAX derivatives.",
}
ENTRY_POINT_GROUP = "drifteval.controllers"
_IMPORT_PATH = re.compile(r"[A-Za-z_][\w]*(\.[A-Za-z_][\w]*)*:[A-Za-z_][\w]*(\.[A-Za-z_][\w]*)*")
_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*")


ERROR_TEXT_LIMIT = 200  # characters of a plugin's exception text in a ControllerError
# whether import-path controllers may be imported here (False inside no_import_paths)
_IMPORT_PATHS_ALLOWED: ContextVar[bool] = ContextVar("drifteval_import_paths", default=True)


class ControllerError(ValueError):
    """A controller reference that cannot be used; the text names it and says why."""


class CodeNotLoaded(ControllerError):
    """What was asked needs the module of an import-path controller, which is not imported here
    (:func:`no_import_paths`, or a command that only reads a spec or a folder)."""


@contextmanager
def no_import_paths() -> Iterator[None]:
    """Inside, building or inspecting an import-path controller raises :class:`CodeNotLoaded`
    rather than importing its module (built-ins and entry points load as usual)."""
    token = _IMPORT_PATHS_ALLOWED.set(False)
    try:
        yield
    finally:
        _IMPORT_PATHS_ALLOWED.reset(token)


@dataclass(frozen=True)
class ControllerInfo:
    """A resolved controller reference."""

    ref: str  # as written by the user
    target: str  # "module:factory"
    source: str  # "built-in", "plugin" (register()), "entry point (<dist>)", "import path"

    @property
    def is_import_path(self) -> bool:
        """Whether the reference is an import path: code named by whoever wrote the spec."""
        return self.source == "import path"

    @property
    def factory(self):
        if self.is_import_path and not _IMPORT_PATHS_ALLOWED.get():
            raise CodeNotLoaded(f"controller {self.ref!r} is an import path: code, imported only "
                                "when runs are launched")
        return _load(self.target, self.ref)

    @property
    def options(self) -> tuple[Option, ...]:
        declared = getattr(self.factory, "options", None)
        return tuple(declared) if declared is not None else from_signature(self.factory)[0]

    @property
    def open_ended(self) -> bool:
        """Whether options beyond the declared ones pass (an undeclared ``**options``)."""
        if getattr(self.factory, "options", None) is not None:
            return False
        return from_signature(self.factory)[1]

    @property
    def relative_cost(self) -> float:
        cost = getattr(self.factory, "relative_cost", 1.0)
        return float(cost) if isinstance(cost, (int, float)) and cost > 0 else 1.0

    @property
    def doc(self) -> str:
        if self.source == "built-in":
            return _BUILTIN_DOCS[self.ref]
        text = (getattr(self.factory, "__doc__", None) or "").strip()
        return text.splitlines()[0] if text else ""

    def check_options(self, values: dict[str, Any]) -> dict[str, Any]:
        """``values`` checked against the declaration (:class:`OptionError` if bad)."""
        return check_all(self.options, values, open_ended=self.open_ended,
                         where=f" of controller {self.ref!r}")


def entry_points() -> dict[str, tuple[str, str]]:
    """Installed plugins: name -> (``module:factory``, distribution)."""
    out = {}
    for ep in metadata.entry_points(group=ENTRY_POINT_GROUP):
        dist = getattr(ep, "dist", None)
        out[ep.name] = (ep.value.strip(), dist.name if dist is not None else "?")
    return out


def resolve(ref: str) -> ControllerInfo:
    """The controller ``ref`` refers to (nothing imported yet); :class:`ControllerError` for a
    reference that is none of the three forms."""
    if not isinstance(ref, str) or not ref:
        raise ControllerError(f"a controller must be a name or 'package.module:factory', got {ref!r}")
    if ref in BUILTIN:
        target = BUILTIN[ref]
        return ControllerInfo(ref, target, "built-in" if _BUILTIN_TARGETS.get(ref) == target
                              else "plugin")
    if ref in _REGISTERED:
        return ControllerInfo(ref, _REGISTERED[ref], "plugin")
    if ":" in ref:
        if not _IMPORT_PATH.fullmatch(ref):
            raise ControllerError(f"controller {ref!r} is not an import path 'package.module:factory'")
        return ControllerInfo(ref, ref, "import path")
    plugins = entry_points()
    if ref in plugins:
        target, dist = plugins[ref]
        return ControllerInfo(ref, target, f"entry point ({dist})")
    known = ", ".join([*BUILTIN, *sorted(set(_REGISTERED) | set(plugins))])
    raise ControllerError(
        f"unknown controller {ref!r}; available: {known} (or an import path 'package.module:factory')"
    )


def available() -> list[ControllerInfo]:
    """Every built-in, registered and installed controller (import paths are open-ended, not
    listed)."""
    others = (set(_REGISTERED) | set(entry_points())) - set(BUILTIN)
    return [resolve(name) for name in [*BUILTIN, *sorted(others)]]


def register(name: str, factory: str | ControllerInfo | Any, *,
             replace: bool = False) -> ControllerInfo:
    """Make ``name`` a controller of this process: the way a plugin that is not an installed
    package registers (tests, notebooks, a script that starts a campaign).

    ``factory``: its ``"package.module:factory"`` path, a :class:`ControllerInfo` (its target),
    or the factory itself, which must be importable by that path (a module-level function, not
    a lambda or a nested function): the pools' workers import it by its path. Nothing is
    imported for a path until the controller is used. It resolves with source ``"plugin"``.

    Raises :class:`ControllerError` for a name that is not valid (:func:`valid_name`), that is a
    built-in's or an installed entry point's, or that is registered already with another factory
    (unless ``replace``). Not thread-safe: register before starting a campaign; the workers
    started afterwards get the table (:func:`registered`)."""
    if not valid_name(name):
        raise ControllerError(f"cannot register controller {name!r}: a name is letters, digits, "
                              "'.', '_' and '-', starting with a letter or digit, at most 64 "
                              "characters")
    target = _target_of(name, factory)
    if name in _BUILTIN_TARGETS:
        raise ControllerError(f"cannot register controller {name!r}: it is a built-in "
                              f"({_BUILTIN_TARGETS[name]}); choose another name")
    plugins = entry_points()
    if name in plugins:
        raise ControllerError(f"cannot register controller {name!r}: the installed package "
                              f"{plugins[name][1]} registers it ({plugins[name][0]}); choose "
                              "another name")
    if not replace and _REGISTERED.get(name, target) != target:
        raise ControllerError(f"cannot register controller {name!r} as {target}: it is "
                              f"registered as {_REGISTERED[name]} (replace=True replaces it)")
    _REGISTERED[name] = target
    return resolve(name)


def unregister(name: str) -> None:
    """Forget a controller :func:`register` added (``KeyError`` if it did not)."""
    del _REGISTERED[name]


def _target_of(name: str, factory: Any) -> str:
    """The ``module:factory`` path of what :func:`register` was given."""
    if isinstance(factory, ControllerInfo):
        return factory.target
    if isinstance(factory, str):
        if not _IMPORT_PATH.fullmatch(factory):
            raise ControllerError(f"cannot register controller {name!r}: {factory!r} is not an "
                                  "import path 'package.module:factory'")
        return factory
    if not callable(factory):
        raise ControllerError(f"cannot register controller {name!r}: give a factory, its "
                              f"'package.module:factory' path or a ControllerInfo, not "
                              f"{type(factory).__name__}")
    target = f"{getattr(factory, '__module__', '')}:{getattr(factory, '__qualname__', '')}"
    if not _importable_as(factory, target, name):
        raise ControllerError(f"cannot register controller {name!r}: the factory {target} is not "
                              "importable by that path (a module-level function of an importable "
                              "module is; the workers import it); give its path instead")
    return target


def _importable_as(factory: Any, target: str, name: str) -> bool:
    """Whether importing ``target`` gives ``factory`` back, in a worker as here (``__main__`` is
    another module there)."""
    if _IMPORT_PATH.fullmatch(target) is None or target.startswith("__main__:"):
        return False
    try:
        return _load(target, name) is factory
    except ControllerError:
        return False


def registered() -> dict[str, str]:
    """The controllers this process knows beyond its installed packages' entry points: the
    built-ins and the registered plugins, name -> ``module:factory``. What a pool hands the
    workers it starts (:func:`adopt`)."""
    return {**BUILTIN, **_REGISTERED}


def adopt(table: dict[str, str]) -> None:
    """Make this process's controllers those of ``table`` (another process's
    :func:`registered`): the names beyond the built-ins become registered plugins."""
    for name, target in table.items():
        if name in BUILTIN or name in _BUILTIN_TARGETS:
            BUILTIN[name] = target
        else:
            _REGISTERED[name] = target


class _DeprecatedTable(MutableMapping):
    """What the name ``CONTROLLERS`` gives for one release: the built-ins and the registered
    plugins; a write registers a plugin (or, for a built-in's name, changes :data:`BUILTIN`),
    without :func:`register`'s checks, as a write to that table always did."""

    def __getitem__(self, name: str) -> str:
        return BUILTIN[name] if name in BUILTIN else _REGISTERED[name]

    def __setitem__(self, name: str, target: str) -> None:
        adopt({name: target})

    def __delitem__(self, name: str) -> None:
        if name in _REGISTERED:
            del _REGISTERED[name]
        else:
            del BUILTIN[name]

    def __iter__(self) -> Iterator[str]:
        return iter(registered())

    def __len__(self) -> int:
        return len(registered())


def __getattr__(name: str) -> Any:
    if name == "CONTROLLERS":
        warn_deprecated("drifteval.control.registry.CONTROLLERS",
                        "drifteval.control.registry.register", stacklevel=3)
        return _DeprecatedTable()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


@lru_cache(maxsize=None)
def _load(target: str, ref: str):
    module_name, _, attr = target.partition(":")
    try:
        module = importlib.import_module(module_name)
    except KeyboardInterrupt:
        raise
    except BaseException as err:  # noqa: BLE001 - any import failure (sys.exit too) is the user's
        raise ControllerError(
            f"controller {ref!r}: module {module_name!r} does not import ({error_text(err)})"
        ) from None
    obj: Any = module
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise ControllerError(f"controller {ref!r}: {module_name!r} has no attribute {attr!r}")
        obj = getattr(obj, part)
    if not callable(obj):
        raise ControllerError(f"controller {ref!r}: {target} is not callable")
    return obj


def make_controller(ref: str, scenario: Any, **options: Any) -> Controller:
    """Build controller ``ref`` for ``scenario`` with ``options``.

    :class:`ControllerError` if it cannot be resolved or imported, if the factory raises, or if
    what it returns lacks ``init``/``step``; :class:`OptionError` (a ``ValueError``) for a bad
    option. ``params`` (a car) goes to the factory unchecked, for a factory that takes the car
    apart from the scenario; otherwise the car is ``scenario.vehicle``.
    """
    info = resolve(ref)
    factory = info.factory
    params = options.pop("params", None)
    values = info.check_options(options)
    if params is not None:
        values["params"] = params
    try:
        ctrl = factory(scenario, **values)
    except (OptionError, ControllerError, KeyboardInterrupt):
        raise
    # a plugin's failure, named for its author; a sys.exit in it too (SystemExit is no Exception)
    except BaseException as err:  # noqa: BLE001
        raise ControllerError(
            f"controller {ref!r}: factory {info.target} raised {error_text(err)}"
        ) from None
    missing = [m for m in ("init", "step") if not callable(getattr(ctrl, m, None))]
    if missing:
        raise ControllerError(
            f"controller {ref!r}: factory {info.target} returned {type(ctrl).__name__}, which has "
            f"no {' and no '.join(missing)} method (see drifteval.control.base)"
        )
    return ctrl


def error_text(err: BaseException, limit: int = ERROR_TEXT_LIMIT) -> str:
    """``Type: text`` of an exception a plugin raised, on one line, the text cut to ``limit``
    characters. An argument that is not a string or a number is named by its type, unless the
    exception writes its own text: the factory ``sys:exit`` raises ``SystemExit(scenario)``,
    whose text would be the whole scenario."""
    simple = all(isinstance(a, (str, int, float, type(None))) for a in err.args)
    if simple or type(err).__str__ is not BaseException.__str__:
        text = " ".join(str(err).split())
    else:
        text = ", ".join(" ".join(str(a).split()) if isinstance(a, (str, int, float)) else
                         f"<{type(a).__name__} object>" for a in err.args)
    if len(text) > limit:
        text = text[: limit - 3] + "..."
    return f"{type(err).__name__}: {text}" if text else type(err).__name__


def valid_name(name: str) -> bool:
    """An arm or controller name usable in file names and tables."""
    return isinstance(name, str) and _NAME.fullmatch(name) is not None and len(name) <= 64
