"""Run a campaign's runs on a Dask cluster, through joblib's dask backend (extra ``dask``): the
executor ``dask`` of :func:`drifteval.campaign.launch.launch`.

drifteval does not grow its own distributed system: :func:`dask_parallel` connects a
``distributed.Client`` to an existing scheduler (or starts a ``LocalCluster`` on loopback when no
address is given), sets the workers up with :class:`WorkerSetup`, and makes joblib's ``dask``
backend the active one. :func:`drifteval.campaign.pool.run_pool` finds that backend's client and
submits every task at once as its own future (:class:`drifteval.campaign.pool.remote.DaskBackend`:
:func:`~drifteval.campaign.pool.remote.run_task_remotely`, the same top-level
:func:`~drifteval.campaign.runner.run_task` as a local worker's, with the same tasks: a batch of
device runs of one key, or one host run; :class:`drifteval.campaign.pool.tasks.Tasks`),
so results stream back to this process, the only writer of the store, as they finish, and one
task's failure is that task's alone; the scheduler hands the tasks out as workers free up or join,
which a batch-queued cluster needs.

- Worker set-up, not forking: every worker (also one that joins or restarts later) runs
  :meth:`WorkerSetup.setup`: the JAX compilation cache (``jax_cache``, e.g. a folder on shared
  storage; else the worker's own ``DRIFTEVAL_JAX_CACHE`` or ``~/.cache/drifteval/jax``), float64
  (importing drifteval configures JAX), for a worker with one thread the core pinning of the
  local pool (:func:`pin_worker_process`: a free core of the worker's own machine, claimed with
  that machine's lock files), and no statistical profiler (:func:`stop_profiler`). The runs
  themselves are called with ``worker=False``, so a cluster's worker is never tied to its
  parent's life (its nanny does that) nor pinned per thread.
- The cluster's processes are spawned, never forked: the ``LocalCluster`` started here is created
  with ``distributed.worker.multiprocessing-method: spawn`` (distributed's default, forced because
  this process has JAX loaded); ``dask worker`` processes are the user's, started fresh.
- Same results as on one machine: every worker must run the same drifteval sources
  (:func:`drifteval.campaign.provenance.source_hash`) and the same numerical packages as this process
  (:func:`check_workers`), else nothing is run. XLA compiles for the host's instruction set, so
  workers with different CPU models get a warning (their rows may differ in the last digits).
- Retries: a task whose worker dies is rescheduled by the scheduler (up to
  ``distributed.scheduler.allowed-failures`` times); runs are deterministic functions of their
  spec (whatever batch they are in), so the retry gives the same rows, and the pool stores each
  run id once. A task the scheduler gives up on (``KilledWorker``) stores its runs as
  ``worker_died``, as on the local pool, and the campaign goes on; ``--retry-failed`` reruns them.
- Time limit: as locally, a task may take the per-run limit times its runs. The task runs in a
  thread of its own on the worker and, past its limit, returns its runs as ``timeout`` rows (the
  local pool's status), so the campaign goes on; the stuck thread is sent ``RunTimeout``, which
  ends a run stuck in Python code but not one stuck in a C call: that thread stays on the worker
  (a daemon thread, asleep or spinning on the worker's core) until the call returns.
"""

from __future__ import annotations

import contextlib
import logging
import os
import socket
import time
from pathlib import Path
from typing import Any, Callable, Iterator

from drifteval.campaign.errors import DaskBackendError

CONNECT_TIMEOUT_S = 20.0
WAIT_FOR_WORKERS_S = 300.0  # an adaptive or batch-queued cluster (dask-jobqueue) starts slowly
PLUGIN_NAME = "drifteval-setup"
# Packages whose versions change the numbers (checked against the parent's on every worker).
NUMERIC_PACKAGES = ("jax", "jaxlib", "numpy", "scipy", "osqp")

_WORKER_ENVIRONMENT: dict[str, Any] | None = None  # a worker's, taken at its set-up


def _worker_plugin_base():
    try:
        from distributed import WorkerPlugin
    except ImportError:  # the extra is not installed: the class is never registered anyway
        return object
    return WorkerPlugin


class WorkerSetup(_worker_plugin_base()):
    """Worker plugin: JAX settings, compilation cache and core pinning, once per worker process.

    ``jax_cache``: the JAX compilation cache folder for the workers (None: their default).
    ``pin``: pin a one-thread worker to a free core of its machine, like a local pool worker.
    ``profile``: keep the worker's statistical profiler (the dashboard's profile page); it walks
    the running thread's stack every 10 ms, which slows the runs down.
    """

    name = PLUGIN_NAME

    def __init__(self, jax_cache: str | None = None, pin: bool = True,
                 profile: bool = False) -> None:
        self.jax_cache = jax_cache
        self.pin = pin
        self.profile = profile

    def setup(self, worker) -> None:
        if self.jax_cache:
            os.environ["DRIFTEVAL_JAX_CACHE"] = self.jax_cache
        # Unpickling this plugin imported drifteval, which configured JAX with the cache folder
        # the worker had then; point JAX at the requested one before the worker compiles.
        from drifteval._jax import cache_dir, configure_jax

        configure_jax()
        if self.jax_cache:
            use_jax_cache(cache_dir())
        if self.pin and worker.state.nthreads == 1:
            pin_worker_process()
        if not self.profile:
            stop_profiler(worker)
        global _WORKER_ENVIRONMENT
        if _WORKER_ENVIRONMENT is None:  # the sources as imported, not as edited since
            _WORKER_ENVIRONMENT = environment()


def use_jax_cache(path: Path) -> None:
    """Make ``path`` JAX's persistent compilation cache. Only before the worker's first
    compilation: JAX opens its cache then and keeps that folder. The stored executables
    (:mod:`drifteval._precompiled`) go beside it."""
    from drifteval._jax import jax  # configured first, so its default folder is replaced

    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError:
        return  # unwritable: the worker runs without that cache rather than fail
    os.environ["DRIFTEVAL_JAX_CACHE"] = str(path)
    jax.config.update("jax_compilation_cache_dir", str(path))


def stop_profiler(worker) -> None:
    """Stop the worker's statistical profiler (``distributed.worker.profile``)."""
    callbacks = getattr(worker, "periodic_callbacks", {})
    for name in ("profile", "profile-cycle"):
        callback = callbacks.pop(name, None)
        if callback is not None:
            callback.stop()


def pin_worker_process() -> int | None:
    """Pin every thread of this process to a core no other drifteval worker of this machine
    holds (:func:`drifteval.campaign.runner.pin_to_free_core`); threads started later inherit it.
    """
    from drifteval.campaign.runner import pin_to_free_core

    return pin_to_free_core()


def environment() -> dict[str, Any]:
    """What must agree between the parent and every worker for bit-identical rows."""
    from importlib.metadata import PackageNotFoundError, version

    import drifteval
    from drifteval.campaign.provenance import source_hash

    env: dict[str, Any] = {"drifteval": f"{drifteval.__version__} (sources {source_hash()})"}
    for name in NUMERIC_PACKAGES:
        try:
            env[name] = version(name)
        except PackageNotFoundError:
            env[name] = None
    return env


def worker_info() -> dict[str, Any]:
    """Run on each worker by :func:`dask_parallel`: its environment, host, pid, core, cache and
    CPU model."""
    from drifteval._jax import jax

    from drifteval.campaign.runner import CORE

    return {"environment": _WORKER_ENVIRONMENT or environment(), "host": socket.gethostname(),
            "pid": os.getpid(), "core": CORE["core"], "cpu": cpu_model(),
            "jax_cache": jax.config.jax_compilation_cache_dir}


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``), else :func:`platform.processor`."""
    import platform

    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def check_workers(infos: dict[str, dict[str, Any]]) -> list[str]:
    """Lines naming each worker whose environment differs from this process's (empty: none)."""
    mine = environment()
    problems = []
    for address, info in sorted(infos.items()):
        theirs = info["environment"]
        diffs = [f"{k} {theirs.get(k)} (here {v})" for k, v in mine.items() if theirs.get(k) != v]
        if diffs:
            problems.append(f"worker {address} on {info['host']}: {', '.join(diffs)}")
    return problems


def _let_workers_arrive(client, quiet_s: float = 3.0, max_s: float = 30.0) -> None:
    """Wait until no worker has joined for ``quiet_s`` (at most ``max_s``): the workers of one
    batch job register within seconds of each other, and joblib runs everything in this process
    if it finds a single worker thread."""
    t0 = last_change = time.monotonic()
    n = len(client.ncores())
    while time.monotonic() - last_change < quiet_s and time.monotonic() - t0 < max_s:
        time.sleep(0.5)
        if len(client.ncores()) != n:
            n, last_change = len(client.ncores()), time.monotonic()


@contextlib.contextmanager
def dask_parallel(scheduler: str | None, *, jobs: int, jax_cache: str | Path | None = None,
                  pin: bool = True,
                  log: Callable[[str], None] = print) -> Iterator[int]:
    """Connect to ``scheduler`` (``tcp://HOST:PORT``; None: a ``LocalCluster`` of ``jobs``
    one-thread worker processes on 127.0.0.1), set the workers up, and make joblib's dask backend
    active inside; yields the number of worker threads. Raises :class:`DaskBackendError`."""
    try:
        import dask
        from distributed import Client, LocalCluster
    except ImportError:
        raise DaskBackendError("--executor dask needs the 'dask' extra: pip install "
                               "'drifteval[dask]' (dask[distributed])") from None
    from joblib import parallel_config

    cache = str(Path(jax_cache).expanduser().resolve()) if jax_cache else None
    with contextlib.ExitStack() as stack:
        stack.enter_context(dask.config.set({"distributed.worker.multiprocessing-method": "spawn"}))
        if scheduler is None:
            cluster = stack.enter_context(LocalCluster(
                n_workers=jobs, threads_per_worker=1, processes=True, host="127.0.0.1",
                dashboard_address=None, silence_logs=logging.ERROR))
            address = cluster.scheduler_address
        else:
            address = scheduler
        try:
            client = stack.enter_context(Client(address, timeout=CONNECT_TIMEOUT_S,
                                                set_as_default=False))
        except (OSError, TimeoutError) as err:
            raise DaskBackendError(f"cannot reach a Dask scheduler at {address} ({err})") from None
        if not client.ncores():
            log(f"dask: waiting up to {WAIT_FOR_WORKERS_S:.0f} s for a worker at {address}")
            try:
                client.wait_for_workers(1, timeout=WAIT_FOR_WORKERS_S)
            except TimeoutError:
                raise DaskBackendError(f"the Dask scheduler at {address} has no worker after "
                                       f"{WAIT_FOR_WORKERS_S:.0f} s") from None
            _let_workers_arrive(client)
        try:  # a worker's exception in setup (or in unpickling the plugin) is raised here
            client.register_plugin(WorkerSetup(cache, pin=pin), name=PLUGIN_NAME)
        except Exception as err:
            raise DaskBackendError(f"drifteval could not set up the Dask workers (is it "
                                   f"installed there?): {type(err).__name__}: {err}") from err
        infos = client.run(worker_info)
        problems = check_workers(infos)
        if problems:
            raise DaskBackendError("the Dask workers must run the same drifteval and numerical "
                                   "packages as this process (their rows would differ): "
                                   + "; ".join(problems))
        n_threads = sum(client.ncores().values())
        hosts = sorted({info["host"] for info in infos.values()})
        log(f"dask: {len(infos)} worker(s), {n_threads} thread(s) on {', '.join(hosts)} via "
            f"{address}" + (f", JAX cache {cache}" if cache else ""))
        if n_threads == 1:
            log("dask: one worker thread in the cluster: joblib runs the runs in this process")
        cpus = sorted({info["cpu"] for info in infos.values()})
        if len(cpus) > 1:  # XLA compiles for each host's instruction set (FMA, vector width)
            log(f"dask: warning: the workers have {len(cpus)} CPU models ({'; '.join(cpus)}); "
                f"rows computed on different ones may differ in the last digits")
        stack.enter_context(parallel_config(backend="dask", client=client,
                                            wait_for_workers_timeout=WAIT_FOR_WORKERS_S))
        try:
            yield n_threads
        except Exception as err:
            from concurrent.futures import CancelledError  # a lost scheduler cancels the runs

            from distributed import KilledWorker
            from distributed.comm import CommClosedError

            if isinstance(err, (KilledWorker, CommClosedError, CancelledError, TimeoutError)):
                raise DaskBackendError(f"the Dask cluster at {address} failed ({err}); the runs "
                                       f"that finished are stored, run the same command again "
                                       f"to resume") from err
            raise
