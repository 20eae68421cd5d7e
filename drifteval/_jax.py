"""JAX settings every process of drifteval uses, made where JAX is first needed.

Every module of drifteval that computes with JAX takes it from here,
``from drifteval._jax import jax, jnp`` (or ``lax``): JAX is imported and configured
(:func:`configure_jax`) at the first use of one of their names, so a command that simulates
nothing (``--help``, ``status``, ``table``, ``query``, ``controllers``) never imports it, and
no model is traced before float64 is on.

- float64 everywhere: without ``jax_enable_x64`` JAX silently downcasts and the tyre and MPC
  derivatives lose the precision the SQP needs (docs/design.md, "Numbers: float64 everywhere").
- synchronous CPU dispatch: every caller waits for each result at once (the closed loop needs
  each period's state on the host), so running the computation on the calling thread saves the
  hand-off to XLA's thread per call (interleaved closed-loop runs of ``bench mpc``: 0-3% per
  period, within this machine's noise; results are bit-identical).
- the persistent compilation cache, so a worker or a second run does not recompile. The folder is
  ``$DRIFTEVAL_JAX_CACHE`` or ``~/.cache/drifteval/jax`` (outside the repository).
- XLA's CPU client with a one-thread intra-op pool (:func:`start_cpu_backend`, about 10 ms at
  import): XLA sizes that pool by the cores the process may use when
  the client is created, and runs every program that is not "sequential" to it on the pool
  (:mod:`drifteval.sim.closed_loop`, ``_SMALL_DOUBLES``). Our programs are far too small to gain
  from two threads: in an unpinned process an ESC batch of 8 took 0.12-0.16 s of CPU per run
  (both cores busy, the pool splitting each step between them) against 0.053 s with one thread,
  and more wall time too. Campaign workers pin themselves to a core as well
  (:mod:`drifteval.campaign.runner`). So XLA reads ``XLA_FLAGS`` when drifteval is imported:
  set it in the environment before that.
- in a process not pinned to one core (``simulate``, the Python API, the tests), a closed loop
  keeps XLA's threads on the caller's core while it runs (:func:`xla_on_callers_core`).
"""

from __future__ import annotations

import contextlib
import os
import sys
import threading
from pathlib import Path

_CONFIGURED = False
_ON_CONFIGURE: list = []  # on_configure's hooks
_BACKEND_STARTED = False
_XLA_THREADS: tuple[int, ...] = ()  # the threads XLA's CPU client started (start_cpu_backend)
# xla_on_callers_core's state: the live scopes by calling thread (core, nesting depth, the
# caller's mask, the threads there were), XLA's threads' masks from before the first scope
_SCOPES: dict[int, dict] = {}
_XLA_SAVED: dict[int, set[int]] = {}
_SCOPES_LOCK = threading.Lock()


class _Configured:
    """A JAX module that is imported, JAX configured first, at the first use of one of its
    names (each name then kept on the instance: later uses cost a plain attribute lookup)."""

    def __init__(self, module: str) -> None:
        self._module = module

    def __getattr__(self, name: str):
        import importlib

        configure_jax()
        value = getattr(importlib.import_module(self._module), name)
        setattr(self, name, value)
        return value

    def __repr__(self) -> str:
        return f"<{self._module}, configured by drifteval at its first use>"


jax = _Configured("jax")
jnp = _Configured("jax.numpy")
lax = _Configured("jax.lax")


def cache_dir() -> Path:
    """``$DRIFTEVAL_JAX_CACHE``, else ``.cache/drifteval/jax`` in the user's home: ``$HOME`` if
    it is an absolute path, else the home the password database gives (an empty or relative
    ``HOME`` would put the cache at ``/.cache`` or under whatever folder a command runs in)."""
    given = os.environ.get("DRIFTEVAL_JAX_CACHE")
    if given:
        return Path(given)
    return _home() / ".cache" / "drifteval" / "jax"


def _home() -> Path:
    home = os.environ.get("HOME", "")
    if os.path.isabs(home):
        return Path(home)
    import pwd

    return Path(pwd.getpwuid(os.getuid()).pw_dir)


def configure_jax() -> None:
    """Idempotent: enable float64 and the persistent compilation cache."""
    global _CONFIGURED
    if _CONFIGURED:
        return
    import jax

    jax.config.update("jax_enable_x64", True)
    jax.config.update("jax_platforms", "cpu")
    jax.config.update("jax_cpu_enable_async_dispatch", False)
    path = cache_dir()
    try:
        path.mkdir(parents=True, exist_ok=True)
        if not os.access(path, os.W_OK | os.X_OK):
            # JAX would warn at every program it fails to write: one line instead
            raise PermissionError(f"{path} is not writable")
        jax.config.update("jax_compilation_cache_dir", str(path))
        # Cache every compiled function, however small or quick to compile.
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    except OSError as err:
        # a read-only home: run without the persistent cache rather than fail
        sys.stderr.write(f"drifteval: running without JAX's compilation cache: {err}\n")
    _CONFIGURED = True
    for hook in _ON_CONFIGURE:
        hook()
    start_cpu_backend()  # ~10 ms


def on_configure(hook) -> None:
    """Call ``hook()`` once JAX is configured (now, if it is): the pytree classes defined
    before JAX was imported register themselves so."""
    _ON_CONFIGURE.append(hook)
    if _CONFIGURED:
        hook()


def start_cpu_backend() -> None:
    """Create XLA's CPU client now, its intra-op pool one thread (idempotent): the client starts
    inside :func:`pinned_to_one_core`. A process already on one core, or a client already created
    (JAX used before drifteval), keeps its pool as it is."""
    global _BACKEND_STARTED, _XLA_THREADS
    if _BACKEND_STARTED:
        return
    import jax

    before = set(thread_ids())
    with pinned_to_one_core():
        try:
            jax.devices()
        except Exception:  # noqa: BLE001 - the first computation will say what is wrong
            return
        _XLA_THREADS = tuple(sorted(set(thread_ids()) - before))
    _BACKEND_STARTED = True


@contextlib.contextmanager
def xla_on_callers_core():
    """XLA's client threads on the calling thread's core for the duration, and the calling
    thread kept there; the masks back afterwards (a closed loop's scope,
    :mod:`drifteval.sim.closed_loop`). ``DRIFTEVAL_PIN_XLA=0`` turns it off.

    A closed loop calls tiny XLA programs thousands of times, and XLA hands part of each to its
    pool thread; on another core every hand-over crosses cores. An S2 MPC run of 400 m in an
    unpinned process took 1.27-1.50 s of wall time, 1.06-1.25 s with the threads on one core
    (median replan 1.20-1.47 -> 1.00-1.09 ms; six alternations in one process), with the same
    bits. In a process already on one core (a campaign worker) nothing moves.

    Threads of one process may each run a run: each scope takes a core no other live scope
    holds (none left: the caller is not moved), XLA's threads follow the newest live scope, so
    a scope stuck in a hung run holds only its own core, and get their earlier masks back when
    the last scope ends. A caller gets its own mask back when its scope ends, as do the threads
    it started meanwhile (they inherited its pin). No other thread is touched."""
    if not _XLA_THREADS or not hasattr(os, "sched_setaffinity") \
            or os.environ.get("DRIFTEVAL_PIN_XLA", "1") == "0":
        yield
        return
    caller = threading.get_native_id()
    with _SCOPES_LOCK:
        scope = _SCOPES.get(caller)
        if scope is not None:  # nested in this thread's own scope
            scope["depth"] += 1
        else:
            scope = _enter(caller)
    try:
        yield
    finally:
        with _SCOPES_LOCK:
            scope["depth"] -= 1
            if scope["depth"] == 0:
                _leave(caller, scope)


def _enter(caller: int) -> dict:
    """Open ``caller``'s scope (the lock held): pin it and XLA's threads to a free core."""
    scope = {"depth": 1, "core": None}
    try:
        allowed = os.sched_getaffinity(caller)
    except OSError:
        return scope
    free = allowed - {s["core"] for s in _SCOPES.values()}
    if not free:
        return scope
    core = _current_core(caller)
    core = core if core in free else min(free)
    before = set(thread_ids())
    scope.update(core=core, mask=allowed, before=before)
    set_affinity(caller, {core})
    _SCOPES[caller] = scope
    _move_xla(core, before)
    return scope


def _leave(caller: int, scope: dict) -> None:
    """Close ``caller``'s scope (the lock held): its mask back, XLA's threads to the newest
    live scope's core, or their earlier masks once none is left."""
    if scope["core"] is None:
        return
    del _SCOPES[caller]
    now = thread_ids()
    pinned = {scope["core"]}
    late = [t for t in now if t not in scope["before"] and t not in _XLA_SAVED]
    for tid in [caller, *late]:
        set_affinity(tid, scope["mask"], only_from=None if tid == caller else pinned)
    if _SCOPES:
        _move_xla(list(_SCOPES.values())[-1]["core"], set(now))
    else:
        for tid, mask in _XLA_SAVED.items():
            set_affinity(tid, mask)
        _XLA_SAVED.clear()


def set_affinity(tid: int, mask: set[int], only_from: set[int] | None = None) -> None:
    """Give thread ``tid`` ``mask`` if it has another one (and, with ``only_from``, only if it
    has that one); a thread that exited meanwhile, or one pinning is not allowed for, is left."""
    try:
        now = os.sched_getaffinity(tid)
        if now != mask and (only_from is None or now == only_from):
            os.sched_setaffinity(tid, mask)
    except OSError:  # exited meanwhile, or pinning is not allowed here
        pass


def _move_xla(core: int, alive: set[int]) -> None:
    """XLA's threads (those still in this process) to ``core``; their masks from before the
    first scope kept in :data:`_XLA_SAVED`."""
    for tid in _XLA_THREADS:
        if tid not in alive:
            continue  # exited: its id may belong to another process by now
        if tid not in _XLA_SAVED:
            try:
                _XLA_SAVED[tid] = os.sched_getaffinity(tid)
            except OSError:
                continue
        set_affinity(tid, {core})


def _current_core(tid: int) -> int | None:
    """The core thread ``tid`` of this process last ran on; None where that cannot be read."""
    try:
        with open(f"/proc/self/task/{tid}/stat") as f:
            return int(f.read().rsplit(")", 1)[1].split()[36])  # field 39, "processor"
    except (OSError, ValueError, IndexError):
        return None


def thread_ids() -> list[int]:
    """This process's thread ids (``[0]``, the calling thread, where ``/proc`` is missing)."""
    try:
        return [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        return [0]


@contextlib.contextmanager
def pinned_to_one_core(core: int | None = None):
    """Pin every thread of this process (XLA's pool included) to ``core`` (default: the lowest
    allowed one), restore each thread's affinity afterwards. Yields the core, or ``None`` where
    the OS has no ``sched_setaffinity``."""
    if not hasattr(os, "sched_setaffinity"):
        yield None
        return
    process_cpus = os.sched_getaffinity(0)
    core = min(process_cpus) if core is None else core
    saved: dict[int, set[int]] = {}
    for tid in thread_ids():
        try:
            saved[tid] = os.sched_getaffinity(tid)
            os.sched_setaffinity(tid, {core})
        except OSError:  # the thread has exited meanwhile, or pinning is not allowed here
            pass
    try:
        yield core
    finally:
        for tid in thread_ids():  # threads started while pinned inherited the pin: undo it too
            set_affinity(tid, saved.get(tid, process_cpus))
