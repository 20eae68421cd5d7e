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
    """Create XLA's CPU client now, its intra-op pool one thread (idempotent): while the client
    starts, this thread is pinned to one of its cores; afterwards it, and the threads the client
    started, get this thread's mask back. A process already on one core, or a client already
    created (JAX used before drifteval), is left as it is."""
    global _BACKEND_STARTED
    if _BACKEND_STARTED:
        return
    import jax

    try:
        mask = os.sched_getaffinity(0)
        before = set(os.listdir("/proc/self/task"))
    except (AttributeError, OSError):  # not Linux: nothing to size
        mask, before = set(), set()
    pin = len(mask) > 1
    if pin:
        try:
            os.sched_setaffinity(0, {min(mask)})
        except OSError:  # not allowed here (a restricted container): XLA sizes its pool itself
            pin = False
    try:
        jax.devices()
    except Exception:  # noqa: BLE001 - the first computation will say what is wrong
        return
    finally:
        if pin:
            started = set(os.listdir("/proc/self/task")) - before
            for tid in [0, *map(int, started)]:
                try:
                    os.sched_setaffinity(tid, mask)
                except OSError:
                    pass  # a thread that ended meanwhile
    _BACKEND_STARTED = True
