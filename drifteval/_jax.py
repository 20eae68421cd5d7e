"""JAX settings every process of drifteval uses.

- float64 everywhere: without ``jax_enable_x64`` JAX silently downcasts and the tyre and MPC
  derivatives lose the precision the SQP needs (design.md, pitfalls).
- synchronous CPU dispatch: every caller waits for each result at once (the closed loop needs
  each period's state on the host), so running the computation on the calling thread saves the
  hand-off to XLA's thread per call (interleaved closed-loop runs of ``bench mpc``: 0-3% per
  period, within this machine's noise; results are bit-identical).
- the persistent compilation cache, so a worker or a second run does not recompile. The folder is
  ``$DRIFTEVAL_JAX_CACHE`` or ``~/.cache/drifteval/jax`` (outside the repository).
"""

from __future__ import annotations

import os
from pathlib import Path

_CONFIGURED = False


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
