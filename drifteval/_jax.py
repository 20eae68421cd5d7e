"""JAX settings every process of drifteval uses.

- float64 everywhere: without ``jax_enable_x64`` JAX silently downcasts and the tyre and MPC
  derivatives lose the precision the SQP needs (design.md, pitfalls).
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
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

_CONFIGURED = False
_BACKEND_STARTED = False


def cache_dir() -> Path:
    return Path(os.environ.get("DRIFTEVAL_JAX_CACHE", Path.home() / ".cache" / "drifteval" / "jax"))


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
        jax.config.update("jax_compilation_cache_dir", str(path))
        # Cache every compiled function, however small or quick to compile.
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    except OSError:
        pass  # a read-only home: run without the persistent cache rather than fail
    _CONFIGURED = True
    start_cpu_backend()  # ~10 ms


def start_cpu_backend() -> None:
    """Create XLA's CPU client now, its intra-op pool one thread (idempotent): the client starts
    inside :func:`pinned_to_one_core`. A process already on one core, or a client already created
    (JAX used before drifteval), keeps its pool as it is."""
    global _BACKEND_STARTED
    if _BACKEND_STARTED:
        return
    import jax

    with pinned_to_one_core():
        try:
            jax.devices()
        except Exception:  # noqa: BLE001 - the first computation will say what is wrong
            return
    _BACKEND_STARTED = True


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
            try:
                os.sched_setaffinity(tid, saved.get(tid, process_cpus))
            except OSError:
                pass
