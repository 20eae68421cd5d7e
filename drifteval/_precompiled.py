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

A file records its whole key (the text, not only the digest that names the file) and the
fingerprint (SHA-256) of the program's StableHLO text, and is loaded only when its key is the
asked one: a file copied under another signature's name is a miss, removed and written again.
With ``DRIFTEVAL_PRECOMPILED=verify`` every load also traces and lowers the function and refuses
an executable whose fingerprint differs (the tests run closed loops so, and compare their rows
with ``=0``, which turns the store off: same bits). A file whose checksums do not match its
contents is a miss, removed and written again; so is one whose first call fails for any reason
(the call is traced instead). The folder of one code key holds one file per signature; the
oldest folders are removed beyond :data:`KEEP_CODE_VERSIONS`.

Who may write the store. An executable is machine code: whoever can write the store runs code
in every process that loads from it, as with JAX's own cache. So the store is used only where
the current user alone can write it: its folders and files must be owned by the user and not
writable by group or others (:func:`_untrusted`); otherwise one line on stderr says why and the
process works without it. Nothing is unpickled but the two parts JAX's serialisation needs (the
executable with its argument descriptions, and the output's pytree structure), each through an
unpickler that admits only the classes those parts are made of (:data:`_PAYLOAD_CLASSES`,
:func:`_tree_class`); the input's structure is the call's own. A file is written with mode 0600
in folders of mode 0700.

What the key cannot see: a function of the package patched at run time (a test's
``monkeypatch``) changes the trace but not the source. Such code turns the store off
(``DRIFTEVAL_PRECOMPILED=0``) and calls :func:`clear`.
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import hashlib
import io
import json
import os
import pickle
import platform
import shutil
import stat
import sys
import threading
import weakref
from pathlib import Path
from typing import Any, Callable

from drifteval._io import atomic_write
from drifteval._jax import cache_dir, configure_jax

ENV = "DRIFTEVAL_PRECOMPILED"  # "1" (default), "0" off, "verify"
# The values ENV may take, by mode (case and surrounding blanks ignored; unset is "on").
MODES = {"on": ("1", "on", "true", "yes"), "off": ("0", "off", "false", "no"),
         "verify": ("verify",)}
KEEP_CODE_VERSIONS = 4  # code-key folders kept (the newest by use)
_MAGIC = b"drifteval-precompiled-2\n"
_HEADER_LEN = 8  # bytes of the header's length, big-endian, after the magic line
# The (module, name) pairs JAX's serialised executable is made of (its _JaxPjrtPickler's output
# for the programs of this package): nothing else is unpickled from a payload. A JAX that needs
# another class makes every load a miss (traced, as without the store), never a wider door.
_PAYLOAD_CLASSES = frozenset({
    ("jax", "P"), ("jax._src.core", "ManualAxisType"), ("jax._src.core", "MemorySpace"),
    ("jax._src.core", "ShapedArray"), ("jax._src.interpreters.pxla", "AllArgsInfo"),
    ("jax._src.interpreters.pxla", "UnloadedMeshExecutable"), ("jax._src.layout", "Layout"),
    ("jax._src.linear_util", "DebugInfo"), ("jax._src.mesh", "AbstractMesh"),
    ("jax._src.named_sharding", "_unpickle_named_sharding"),
    ("jax._src.sharding_impls", "_unpickle_single_device_sharding"),
    ("jax._src.stages", "ArgInfo"), ("jaxlib._jax", "DeviceList"), ("numpy", "dtype"),
})
# A pytree structure's pickle: the structure class and JAX's registries, and the node classes
# (this package's: _tree_class).
_TREE_CLASSES = frozenset({("jaxlib._jax.pytree", "PyTreeDef"),
                           ("jax._src.tree_util", "default_registry"),
                           ("jax._src.tree_util", "tracing_registry")})
# JAX options that change what a trace or a compile produces.
_JAX_OPTIONS = ("jax_enable_x64", "jax_default_matmul_precision", "jax_numpy_rank_promotion",
                "jax_numpy_dtype_promotion", "jax_platforms", "jax_threefry_partitionable",
                "jax_default_prng_impl", "jax_disable_jit")

_code_key: str | None = None
_pruned = False
_checked: dict[Path, str | None] = {}  # each folder met: why it is not trusted, or None
_warned: set[str] = set()  # the warnings this process has written (each once)
_lock = threading.Lock()
_ALL: weakref.WeakSet = weakref.WeakSet()  # every Precompiled, for clear()
_generation = 0  # clear()'s count


class _NotExact(Exception):
    """A value the key cannot encode exactly: the call is traced instead."""


class _NoStore(_NotExact):
    """The store cannot serve this process (:func:`_folder`): the call is traced instead."""


class ModeError(ValueError):
    """``DRIFTEVAL_PRECOMPILED`` holds a value that is none of :data:`MODES`."""


def mode() -> str:
    """``"on"``, ``"off"`` or ``"verify"``, from :data:`ENV`; :class:`ModeError` for a value
    that is none of :data:`MODES` (a typo must not silently mean "on")."""
    value = os.environ.get(ENV, "1").strip().lower()
    for name, values in MODES.items():
        if value in values:
            return name
    allowed = ", ".join(v for values in MODES.values() for v in values)
    raise ModeError(f"{ENV} must be one of {allowed}, got {os.environ.get(ENV)!r}")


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
        key = _key_text(self.name, self.tag, _exact(statics), _tree_exact(sig[1]),
                        _avals_text(sig[2]))
        folder = _folder()
        if folder is None:  # a store this process may not trust: traced
            raise _NoStore(store_root())
        path = folder / f"{_digest(key)}.bin"
        verify = mode() == "verify"
        stored = _read(path, key)
        if stored is not None:
            fingerprint, payload, out_tree = stored
            if verify and fingerprint != self._fingerprint(args, kwargs, statics):
                raise RuntimeError(f"{path}: the stored executable of {self.name} is not the "
                                   "program its trace gives now (a key misses an input)")
            try:
                compiled = _load(payload, out_tree, _in_tree(args, kwargs))
            except Exception:  # noqa: BLE001 - an unreadable file is a miss, written again
                path.unlink(missing_ok=True)
            else:
                self.loaded += 1
                return self._first_call_checked(sig, compiled, path, dict(statics))
        lowered = self.jit.lower(*args, **kwargs, **dict(statics))
        # Compiled afresh, not through the persistent cache: such an executable serialises
        # without its machine code (it loads, then fails at its first call with "Function ...
        # not found"). XLA compiles one program to the same code either way.
        compiled = _compile_uncached(lowered)
        self.stored += _write(path, key, _fingerprint_of(lowered), compiled)
        return compiled

    def _first_call_checked(self, sig, compiled, path: Path, static: dict) -> Callable:
        """``compiled``, whose first call falls back to the jit (and removes the file) if it
        fails for any reason: a loaded executable that cannot run is a miss, and an error of
        the call itself is raised again by the jit."""

        def first(*a, **k):
            try:
                out = compiled(*a, **k)
            except Exception:  # noqa: BLE001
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
    _checked.clear()  # the store's folders are checked again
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


def _key_text(*parts: Any) -> str:
    """A stored program's whole key: the code key and what names the call's program."""
    return repr((code_key(), *parts))


def _digest(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()[:40]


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


def _folder() -> Path | None:
    """The code key's folder, made private if new; None if this process may not trust it
    (:func:`_untrusted`, said once on stderr)."""
    global _pruned
    folder = store_root() / code_key()
    with _lock:
        if folder not in _checked:
            why = _checked[folder] = _prepare(folder)
            if why:
                _warn_once(f"drifteval: not using the store of compiled programs: {why}; "
                           f"make it private to you (chmod 700) or set {ENV}=0")
            elif not _pruned:
                _pruned = True
                _prune(folder)
    return None if _checked[folder] else folder


def _prepare(folder: Path) -> str | None:
    """Make ``folder`` (and the store's root) if missing, mode 0700; why either may not be
    trusted, or None."""
    for path in (folder.parent, folder):
        try:
            path.mkdir(mode=0o700, exist_ok=True)
        except OSError:
            return None  # cannot be made (a read-only disk): each write fails quietly instead
        why = _untrusted(path)
        if why:
            return why
    return None


def _untrusted(path: Path, *, follow: bool = True) -> str | None:
    """Why ``path`` may have been written by someone other than the current user (not owned by
    them, or writable by group or others; without ``follow``, a symbolic link), or None."""
    try:
        st = path.stat() if follow else path.lstat()
    except OSError:
        return None  # gone: nothing to load
    if not follow and stat.S_ISLNK(st.st_mode):
        return f"{path} is a symbolic link"
    if st.st_uid != os.getuid():
        return f"{path} is owned by uid {st.st_uid}, not by you (uid {os.getuid()})"
    if st.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
        return f"{path} is writable by group or others (mode {stat.S_IMODE(st.st_mode):o})"
    return None


def _warn_once(line: str) -> None:
    if line not in _warned:
        _warned.add(line)
        sys.stderr.write(line + "\n")


def _prune(keep: Path) -> None:
    """Mark ``keep`` as used, and remove the oldest code-key folders beyond the newest few."""
    try:
        keep.mkdir(mode=0o700, parents=True, exist_ok=True)
        os.utime(keep)
        folders = sorted((p for p in keep.parent.iterdir() if p.is_dir()),
                         key=lambda p: p.stat().st_mtime, reverse=True)
    except OSError:
        return
    for old in folders[KEEP_CODE_VERSIONS:]:
        if old != keep:
            shutil.rmtree(old, ignore_errors=True)


# A stored file: _MAGIC, the header's length (_HEADER_LEN bytes), the header (JSON: the key, the
# fingerprint, each part's length and SHA-256), then the parts: JAX's serialised executable and
# the pickled output structure.
_PARTS = ("payload", "out_tree")


def _read(path: Path, key: str) -> tuple[str, bytes, bytes] | None:
    """``(fingerprint, payload, out_tree)`` of the file stored for ``key``, else None: a file
    of another key, another format or damaged is removed; one another user could have written
    is left alone, said once on stderr."""
    why = _untrusted(path, follow=False)
    if why:
        _warn_once(f"drifteval: not loading a stored compiled program: {why}")
        return None
    try:
        blob = path.read_bytes()
    except OSError:
        return None
    parts = _parse(blob, key)
    if parts is None:
        path.unlink(missing_ok=True)
    return parts


def _parse(blob: bytes, key: str) -> tuple[str, bytes, bytes] | None:
    header = _header(blob)
    if header is None or header.get("key") != key:
        return None
    try:
        parts, at = [], header["_end"]
        for name in _PARTS:
            n, digest = header[name]
            part = blob[at : at + n]
            if len(part) != n or hashlib.sha256(part).hexdigest() != digest:
                return None
            parts.append(part)
            at += n
        return (str(header["fingerprint"]), *parts) if at == len(blob) else None
    except (ValueError, KeyError, TypeError):
        return None


def _header(blob: bytes) -> dict | None:
    """A stored file's header (its key, fingerprint and parts' lengths and checksums; ``_end``:
    where the parts begin), or None if ``blob`` is not of this format."""
    head = len(_MAGIC) + _HEADER_LEN
    if blob[: len(_MAGIC)] != _MAGIC or len(blob) < head:
        return None
    size = int.from_bytes(blob[len(_MAGIC) : head], "big")
    try:
        header = json.loads(blob[head : head + size])
    except ValueError:
        return None
    if not isinstance(header, dict):
        return None
    header["_end"] = head + size
    return header


def _write(path: Path, key: str, fingerprint: str, compiled) -> bool:
    """Store ``compiled`` for ``key``; whether it was (best effort: a read-only or full disk, or
    a program XLA cannot serialise, only loses the saving)."""
    try:
        from jax.experimental import serialize_executable

        payload, _in, out_tree = serialize_executable.serialize(compiled)
        parts = {"payload": payload, "out_tree": pickle.dumps(out_tree)}
        header = {"key": key, "fingerprint": fingerprint}
        header.update({n: [len(b), hashlib.sha256(b).hexdigest()] for n, b in parts.items()})
        text = json.dumps(header).encode()
        blob = b"".join([_MAGIC, len(text).to_bytes(_HEADER_LEN, "big"), text, *parts.values()])
        def private(f) -> None:
            os.fchmod(f.fileno(), 0o600)
            f.write(blob)

        atomic_write(path, private)
    except Exception:  # noqa: BLE001
        return False
    return True


def _in_tree(args, kwargs):
    """The input structure of a call's executable: that of its dynamic arguments, as
    ``jax.stages.Compiled`` has it (``args_info``)."""
    from drifteval._jax import jax

    return jax.tree_util.tree_structure((args, kwargs))


def _load(payload: bytes, out_tree: bytes, in_tree):
    """The executable of a stored file's parts, each unpickled admitting only its classes."""
    from drifteval._jax import jax
    from jax.experimental import serialize_executable as se

    class Payload(se._JaxPjrtUnpickler):
        def find_class(self, module, name):
            if (module, name) not in _PAYLOAD_CLASSES:
                raise pickle.UnpicklingError(f"{module}.{name} is not part of an executable")
            return super().find_class(module, name)

    class Tree(pickle.Unpickler):
        def find_class(self, module, name):
            return _tree_class(module, name, super().find_class)

    backend = jax.devices()[0].client
    unloaded, args_info_flat, no_kwargs = Payload(io.BytesIO(payload), backend).load()
    out = Tree(io.BytesIO(out_tree)).load()
    if not isinstance(out, jax.tree_util.PyTreeDef):
        raise pickle.UnpicklingError("the stored output structure is not a pytree structure")
    args_info = in_tree.unflatten(args_info_flat)
    return jax.stages.Compiled(unloaded.load(), [], args_info, out, no_kwargs=no_kwargs)


def _tree_class(module: str, name: str, find: Callable) -> Any:
    """A class a stored output structure may name: JAX's structure and registries, or a class
    of this package (a named tuple or pytree node, whose code the code key covers)."""
    if (module, name) in _TREE_CLASSES:
        return find(module, name)
    if module == "drifteval" or module.startswith("drifteval."):
        found = find(module, name)
        if isinstance(found, type):
            return found
    raise pickle.UnpicklingError(f"{module}.{name} is not part of a pytree structure")
