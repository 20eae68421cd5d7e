"""Where controllers come from: built-in names, installed plugins, import paths.

A controller reference (in a spec's ``[grid] controller`` / ``[arms.X] controller``, in
``drifteval simulate --controller``, in a run row's ``controller`` column) is one of

- a built-in name: ``mpc``, ``esc`` (:data:`BUILTIN`);
- a name an installed package registers in the entry-point group ``drifteval.controllers``
  (``[project.entry-points."drifteval.controllers"] mylk = "mypkg.lk:make_controller"``);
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
from contextlib import contextmanager
from contextvars import ContextVar
from dataclasses import dataclass
from functools import lru_cache
from importlib import metadata
from typing import Any, Iterator

from drifteval.control.base import Controller
from drifteval.control.options import Option, OptionError, check_all, from_signature

BUILTIN: dict[str, str] = {
    "esc": "drifteval.control.esc:make_esc",
    "mpc": "drifteval.control.mpc:make_mpc",
}
CONTROLLERS = BUILTIN  # the name of this table before plugins existed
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
    source: str  # "built-in", "entry point <dist>", "import path"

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
        return ControllerInfo(ref, BUILTIN[ref], "built-in")
    if ":" in ref:
        if not _IMPORT_PATH.fullmatch(ref):
            raise ControllerError(f"controller {ref!r} is not an import path 'package.module:factory'")
        return ControllerInfo(ref, ref, "import path")
    plugins = entry_points()
    if ref in plugins:
        target, dist = plugins[ref]
        return ControllerInfo(ref, target, f"entry point ({dist})")
    known = ", ".join([*BUILTIN, *sorted(plugins)])
    raise ControllerError(
        f"unknown controller {ref!r}; available: {known} (or an import path 'package.module:factory')"
    )


def available() -> list[ControllerInfo]:
    """Every built-in and installed controller (import paths are open-ended, not listed)."""
    plugins = entry_points()
    return [resolve(name) for name in [*BUILTIN, *sorted(set(plugins) - set(BUILTIN))]]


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
    option. ``params`` (a car) is passed through to the factory for callers of the earlier
    registry; new code puts the car in ``scenario.vehicle``.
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
