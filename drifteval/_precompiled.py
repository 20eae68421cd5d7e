"""Compiled programs stored on disk, so a new process runs its first period without tracing.

JAX's persistent compilation cache saves XLA's compile, but a new process still traces every
jitted function to a jaxpr and lowers it to StableHLO before the cache is even asked: for the
closed loop's period, the OCP's linearisation and the sparsity patterns that is most of a
worker's first run. :func:`precompiled` wraps a function as ``jax.jit`` does and keeps, beside
the persistent cache, the compiled executable of each signature it meets
(``jax.experimental.serialize_executable``: XLA's own serialised executable, the form the
persistent cache stores), loaded at the next process's first call instead of tracing.

When a stored program is the same program. A file is keyed by everything its trace reads:

- the code: every source file of the package (a new commit, or an edit, is a new folder), the
  versions of Python, JAX, jaxlib and numpy, the JAX options that change programs, ``XLA_FLAGS``,
  and the machine (the CPU's model and feature flags, XLA's device and platform version);
- the function (module and qualified name) and a ``tag`` for what it closes over;
- the call: its pytree structure, every array's shape, dtype and weak type, and the values of
  the static arguments, encoded exactly (:func:`_exact`). A static argument, or a node of the
  arguments' tree, that is not plain data (numbers, strings, tuples, named tuples, frozen
  dataclasses defined in this package) cannot be keyed exactly, say a user's policy class: that
  call is traced as ``jax.jit`` would, never precompiled.

With the key the file stores the fingerprint (SHA-256) of the program's StableHLO text; with
``DRIFTEVAL_PRECOMPILED=verify`` every load also traces and lowers the function and refuses an
executable whose fingerprint differs (the tests run closed loops so, and compare their rows with
``=0``, which turns the store off: same bits). A file whose checksum does not match its contents
is a miss, removed and written again. The folder of one code key holds one file per signature;
the oldest folders are removed beyond :data:`KEEP_CODE_VERSIONS`.

What the key cannot see: a function of the package patched at run time (a test's
``monkeypatch``) changes the trace but not the source. Such code turns the store off
(``DRIFTEVAL_PRECOMPILED=0``) and calls :func:`clear`.
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import hashlib
import os
import pickle
import platform
import shutil
import sys
import threading
import weakref
from pathlib import Path
from typing import Any, Callable

from drifteval._io import atomic_write
from drifteval._jax import cache_dir, configure_jax

ENV = "DRIFTEVAL_PRECOMPILED"  # "1" (default), "0" off, "verify"
KEEP_CODE_VERSIONS = 4  # code-key folders kept (the newest by use)
_MAGIC = b"drifteval-precompiled-1\n"
# JAX options that change what a trace or a compile produces.
_JAX_OPTIONS = ("jax_enable_x64", "jax_default_matmul_precision", "jax_numpy_rank_promotion",
                "jax_numpy_dtype_promotion", "jax_platforms", "jax_threefry_partitionable",
                "jax_default_prng_impl", "jax_disable_jit")

_code_key: str | None = None
_pruned = False
_lock = threading.Lock()
_ALL: weakref.WeakSet = weakref.WeakSet()  # every Precompiled, for clear()
_generation = 0  # clear()'s count


class _NotExact(Exception):
    """A value the key cannot encode exactly: the call is traced instead."""


def mode() -> str:
    value = os.environ.get(ENV, "1").strip().lower()
    return {"0": "off", "off": "off", "false": "off", "verify": "verify"}.get(value, "on")


def precompiled(fun: Callable | None = None, *, static_argnames: tuple[str, ...] = (),
                tag: str = "", name: str | None = None):
    """``jax.jit(fun, static_argnames=...)`` whose compiled programs are stored on disk (see the
    module docstring). ``tag``: what ``fun`` closes over that the source does not fix (a
    horizon length); ``name``: the key's name of ``fun`` (default its module and qualified
    name). Usable as a decorator factory."""
    if fun is None:
        return lambda f: Precompiled(f, tuple(static_argnames), tag, name)
    return Precompiled(fun, tuple(static_argnames), tag, name)


class Precompiled:
    """See :func:`precompiled`."""

    def __init__(self, fun: Callable, static_argnames: tuple[str, ...], tag: str,
                 name: str | None):
        import inspect

        self.fun = fun
        # the positions of the parameters, so a static argument given by position is found
        params = list(inspect.signature(fun).parameters)
        self._names = tuple(params)
        self._first_static = min((params.index(n) for n in static_argnames), default=len(params))
        self.static_argnames = static_argnames
        self.name = name or f"{fun.__module__}.{getattr(fun, '__qualname__', repr(fun))}"
        self.tag = tag
        self._memo: dict[Any, Callable] = {}
        self.loaded = 0  # executables loaded from disk, compiled and stored (for tests, bench)
        self.stored = 0
        _ALL.add(self)

    @functools.cached_property
    def jit(self):
        """The plain ``jax.jit`` of the function (made at the first call: importing a module of
        precompiled functions does not import JAX)."""
        from drifteval._jax import jax

        return jax.jit(self.fun, static_argnames=self.static_argnames)

    def __call__(self, *args, **kwargs):
        if len(args) > self._first_static:  # statics by position: as keywords
            kwargs.update(zip(self._names[self._first_static : len(args)],
                              args[self._first_static :]))
            args = args[: self._first_static]
        return self._lookup(args, kwargs)[1](*args, **kwargs)

    def _lookup(self, args, kwargs) -> tuple[Any, Callable]:
        """The signature of a call (None if a static is unhashable) and its callable; takes the
        static arguments out of ``kwargs``."""
        statics = tuple((k, kwargs.pop(k)) for k in self.static_argnames if k in kwargs)
        try:
            sig = self._signature(args, kwargs, statics)
            fn = self._memo.get(sig)
        except TypeError:  # an unhashable static: jax.jit says what is wrong
            sig, fn = None, None
        return sig, fn or self._resolve(sig, args, kwargs, statics)

    def _cache_size(self) -> int:
        """The signatures met so far, each a program of its own (as ``jax.jit``'s)."""
        return len(self._memo)

    def bind(self, **statics) -> Callable:
        """The function with its static arguments fixed, for a hot loop: after the first call
        it calls the executable straight away (which checks the arguments' structure, shapes
        and dtypes itself: another signature is resolved anew)."""
        held: list[Callable] = []
        held_in: list[int] = [-1]  # the generation (clear()) held[0] was resolved in

        def call(*args):
            if held and held_in[0] == _generation:
                try:
                    return held[0](*args)
                except TypeError:  # arguments of another signature
                    pass
            kwargs = dict(statics)
            sig, fn = self._lookup(args, kwargs)
            out = fn(*args, **kwargs)
            held[:] = [self._memo.get(sig, fn) if sig is not None else fn]
            held_in[0] = _generation
            return out

        return call

    def _signature(self, args, kwargs, statics):
        from drifteval._jax import jax

        leaves, tree = jax.tree_util.tree_flatten((args, kwargs))
        return statics, tree, tuple(_aval(x) for x in leaves)

    def _resolve(self, sig, args, kwargs, statics) -> Callable:
        """The callable for a new signature: a stored or new executable, or the plain jit."""
        fn = None
        if sig is not None and mode() != "off":
            try:
                fn = self._executable(sig, args, kwargs, statics)
            except _NotExact:
                fn = None
        if fn is None:
            static = dict(statics)

            def fn(*a, **k):
                return self.jit(*a, **k, **static)

        if sig is not None:
            self._memo[sig] = fn
        return fn

    def _executable(self, sig, args, kwargs, statics) -> Callable:
        key = _digest(self.name, self.tag, _exact(statics), _tree_exact(sig[1]),
                      _avals_text(sig[2]))
        path = _folder() / f"{key}.bin"
        verify = mode() == "verify"
        stored = _read(path)
        if stored is not None:
            fingerprint, payload = stored
            if verify and fingerprint != self._fingerprint(args, kwargs, statics):
                raise RuntimeError(f"{path}: the stored executable of {self.name} is not the "
                                   "program its trace gives now (a key misses an input)")
            try:
                from jax.experimental import serialize_executable

                compiled = serialize_executable.deserialize_and_load(*pickle.loads(payload))
                self.loaded += 1
                return self._first_call_checked(sig, compiled, path, dict(statics))
            except Exception:  # noqa: BLE001 - an unreadable file is a miss, written again
                path.unlink(missing_ok=True)
        lowered = self.jit.lower(*args, **kwargs, **dict(statics))
        # Compiled afresh, not through the persistent cache: such an executable serialises
        # without its machine code (it loads, then fails at its first call with "Function ...
        # not found"). XLA compiles one program to the same code either way.
        compiled = _compile_uncached(lowered)
        self.stored += _write(path, _fingerprint_of(lowered), compiled)
        return compiled

    def _first_call_checked(self, sig, compiled, path: Path, static: dict) -> Callable:
        """``compiled``, whose first call falls back to the jit (and removes the file) if the
        loaded executable cannot run."""

        def first(*a, **k):
            from drifteval._jax import jax

            try:
                out = compiled(*a, **k)
            except jax.errors.JaxRuntimeError:
                path.unlink(missing_ok=True)
                self._memo[sig] = lambda *a, **k: self.jit(*a, **k, **static)
                return self.jit(*a, **k, **static)
            self._memo[sig] = compiled
            return out

        return first

    def _fingerprint(self, args, kwargs, statics) -> str:
        return _fingerprint_of(self.jit.lower(*args, **kwargs, **dict(statics)))


def clear() -> None:
    """Forget every precompiled function's programs in this process (as ``jax.clear_caches``
    does for jitted ones): their next calls look them up again. A test that patches a function
    the programs call (which no key sees) clears, and turns the store off (``ENV=0``)."""
    global _generation
    _generation += 1  # bound callables (bind) resolve again
    for fn in list(_ALL):
        fn._memo.clear()
        fn.__dict__.pop("jit", None)


def _compile_uncached(lowered):
    """XLA's compile of ``lowered`` with the persistent cache out of the way: JAX decides once per
    process whether it uses that cache, so the switch is reset around the compile (an executable
    compiled while the cache is in use serialises without its machine code). JAX's memos of
    programs this process compiled before are passed by too (they may hold such an executable):
    the lowering's own (``compiler_options`` given, though empty: the same options) and the
    compile's (cleared)."""
    from drifteval._jax import jax
    from jax.experimental.compilation_cache import compilation_cache

    with _lock:
        was = jax.config.jax_enable_compilation_cache
        jax.config.update("jax_enable_compilation_cache", False)
        compilation_cache.reset_cache()
        try:
            from jax._src.interpreters import pxla

            getattr(pxla._cached_compilation, "cache_clear", lambda: None)()
        except (ImportError, AttributeError):
            pass  # another JAX: the first load's check still catches an executable without code
        try:
            return lowered.compile(compiler_options={})
        finally:
            jax.config.update("jax_enable_compilation_cache", was)
            compilation_cache.reset_cache()


def _fingerprint_of(lowered) -> str:
    return hashlib.sha256(lowered.as_text().encode()).hexdigest()


def _aval(x) -> tuple:
    """Shape, dtype and weak type of one argument leaf (as jax.jit would see it); the call's
    memo key, so kept cheap (the dtype as an object: its text only for the file's key)."""
    if isinstance(x, (bool, int, float, complex)):
        return ("weak", type(x))
    try:
        return (x.shape, x.dtype, getattr(x, "weak_type", False))
    except AttributeError:
        import numpy as np

        x = np.asarray(x)
        return (x.shape, x.dtype, False)


def _avals_text(avals: tuple) -> str:
    return repr(tuple((a[0], a[1].__name__) if a[0] == "weak" else (tuple(a[0]), str(a[1]),
                                                                    bool(a[2]))
                      for a in avals))


def _exact(value: Any) -> str:
    """A text that determines ``value`` exactly, or :class:`_NotExact`."""
    if value is None or isinstance(value, (bool, int, str)):
        return f"{type(value).__name__}:{value!r}"
    if isinstance(value, float):
        return f"float:{value.hex()}"
    if isinstance(value, enum.Enum):
        return f"{_own_class(type(value))}.{value.name}"
    if isinstance(value, tuple) and hasattr(value, "_fields"):  # a named tuple
        inner = ",".join(_exact(v) for v in value)
        return f"{_own_class(type(value))}({inner})"
    if isinstance(value, (tuple, list)):
        return f"{type(value).__name__}[{','.join(_exact(v) for v in value)}]"
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        if not type(value).__dataclass_params__.frozen:
            raise _NotExact(type(value))
        inner = ",".join(f"{f.name}={_exact(getattr(value, f.name))}"
                         for f in dataclasses.fields(value))
        return f"{_own_class(type(value))}({inner})"
    import numpy as np

    if isinstance(value, np.generic):
        return f"{value.dtype}:{value.tobytes().hex()}"
    if isinstance(value, np.ndarray):
        return f"{value.dtype}{value.shape}:{np.ascontiguousarray(value).tobytes().hex()}"
    if isinstance(value, np.dtype):
        return f"dtype:{value}"
    from drifteval._jax import jax

    if isinstance(value, jax.tree_util.PyTreeDef):
        return _tree_exact(value)
    raise _NotExact(type(value))


def _own_class(cls: type) -> str:
    """A class whose code the code key covers (this package, the standard library's builtins)."""
    module = cls.__module__ or ""
    if not (module == "builtins" or module.startswith("drifteval.") or module.startswith("jax.")):
        raise _NotExact(cls)
    return f"{module}.{cls.__qualname__}"


def _tree_exact(tree) -> str:
    """A pytree structure exactly: each node's type (a class of this package, JAX's or a builtin
    container) and its static data."""
    node = tree.node_data()
    children = ",".join(_tree_exact(c) for c in tree.children())
    if node is None:
        return "*" if tree.num_leaves == 1 and not tree.children() else f"leafless({tree.num_nodes})"
    kind, aux = node
    return f"{_own_class(kind)}<{_exact(aux)}>({children})"


def _digest(*parts: Any) -> str:
    return hashlib.sha256(repr(parts).encode()).hexdigest()[:40]


def code_key() -> str:
    """The key of the code and the machine (see the module docstring)."""
    global _code_key
    if _code_key is None:
        configure_jax()
        from drifteval._jax import jax
        import jaxlib
        import numpy as np

        h = hashlib.sha256()
        root = Path(__file__).resolve().parent
        for path in sorted(root.rglob("*.py")):
            h.update(path.relative_to(root).as_posix().encode() + b"\0" + path.read_bytes())
        device = jax.devices()[0]
        facts = (sys.version, jax.__version__, jaxlib.__version__, np.__version__,
                 tuple((o, str(getattr(jax.config, o, None))) for o in _JAX_OPTIONS),
                 os.environ.get("XLA_FLAGS", ""), platform.machine(), _cpu(),
                 device.platform, device.device_kind,
                 getattr(device.client, "platform_version", ""))
        h.update(repr(facts).encode())
        _code_key = h.hexdigest()[:24]
    return _code_key


def _cpu() -> str:
    """The CPU's model and feature flags (an executable is compiled for the host's features)."""
    try:
        with open("/proc/cpuinfo") as f:
            lines = f.read().split("\n\n")[0].splitlines()
    except OSError:
        return platform.processor()
    keep = ("model name", "flags", "vendor_id", "cpu family", "model\t")
    return "\n".join(line for line in lines if line.startswith(keep))


def store_root() -> Path:
    base = cache_dir()
    return base.with_name(base.name + "-precompiled")


def _folder() -> Path:
    folder = store_root() / code_key()
    with _lock:
        global _pruned
        if not _pruned:
            _pruned = True
            _prune(folder)
    return folder


def _prune(keep: Path) -> None:
    """Mark ``keep`` as used, and remove the oldest code-key folders beyond the newest few."""
    try:
        keep.mkdir(parents=True, exist_ok=True)
        os.utime(keep)
        folders = sorted((p for p in keep.parent.iterdir() if p.is_dir()),
                         key=lambda p: p.stat().st_mtime, reverse=True)
    except OSError:
        return
    for old in folders[KEEP_CODE_VERSIONS:]:
        if old != keep:
            shutil.rmtree(old, ignore_errors=True)


def _read(path: Path) -> tuple[str, bytes] | None:
    """``(fingerprint, payload)`` of a stored file whose checksum holds, else None (removed)."""
    try:
        blob = path.read_bytes()
    except OSError:
        return None
    head = len(_MAGIC)
    if blob[:head] == _MAGIC and len(blob) > head + 128:
        digest, fingerprint = blob[head : head + 64], blob[head + 64 : head + 128]
        payload = blob[head + 128 :]
        if hashlib.sha256(payload).hexdigest().encode() == digest:
            return fingerprint.decode(), payload
    path.unlink(missing_ok=True)
    return None


def _write(path: Path, fingerprint: str, compiled) -> bool:
    """Store ``compiled``; whether it was (best effort: a read-only or full disk, or a program
    XLA cannot serialise, only loses the saving)."""
    try:
        from jax.experimental import serialize_executable

        payload = pickle.dumps(serialize_executable.serialize(compiled))
        blob = _MAGIC + hashlib.sha256(payload).hexdigest().encode() + fingerprint.encode() + payload
        atomic_write(path, lambda f: f.write(blob))
    except Exception:  # noqa: BLE001
        return False
    return True
