"""Fixtures shared by several test modules; plain helpers are in tests/helpers.py."""

import json
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest

from drifteval._jax import configure_jax

configure_jax()  # float64 and the compilation cache before any test computes with JAX


@pytest.fixture
def count_runs(monkeypatch):
    """The run ids that in-process (--jobs 1) pools hand to run_task, in order."""
    import drifteval.campaign.pool.inline as inline  # the --jobs 1 runner, which calls run_task

    calls = []
    original = inline.run_task

    def counting(specs, worker=False):
        calls.extend(spec.run_id for spec in specs)
        return original(specs, worker=worker)

    monkeypatch.setattr(inline, "run_task", counting)
    return calls


# -- finished campaigns that several modules read (never write) ----------------------------------


@pytest.fixture(scope="session")
def one_run_folder(tmp_path_factory) -> Path:
    """A finished campaign of one ESC run (S2, 150 m, 20 m/s), with its trace."""
    from tests.helpers import run_cli, write_spec

    tmp = tmp_path_factory.mktemp("one-run")
    spec = write_spec(tmp / "c.toml", sets=1, speeds=(20,))
    result = run_cli("run", spec, "--results", tmp / "r", "--jobs", 1)
    assert result.exit_code == 0, result.output
    return tmp / "r" / "c"


@pytest.fixture(scope="session")
def adaptive_search_folder(tmp_path_factory) -> Path:
    """The finished TPE search :data:`tests.helpers.ADAPTIVE_SEARCH` (campaign ``srch``, 8 runs,
    ``--jobs 1``)."""
    from tests.helpers import ADAPTIVE_SEARCH, run_cli

    tmp = tmp_path_factory.mktemp("search")
    path = tmp / "srch.toml"
    path.write_text(ADAPTIVE_SEARCH.format(name="srch"))
    result = run_cli("run", path, "--results", tmp / "r", "--jobs", 1)
    assert result.exit_code == 0, result.output
    return tmp / "r" / "srch"


# -- a Dask cluster on loopback -----------------------------------------------------------------

DASK = [sys.executable, "-m", "dask"]


@pytest.fixture
def loopback_scheduler(tmp_path):
    """A `dask scheduler` on 127.0.0.1 and ``add_workers(n)``, which starts one-thread
    `dask worker` processes (no nanny, so a killed worker stays dead), as on a cluster's nodes."""
    pytest.importorskip("distributed")
    from tests.helpers import wait_until

    work = tmp_path / "cluster"
    work.mkdir()
    log = open(work / "cluster.log", "wb")
    procs: list[subprocess.Popen] = []
    cluster = SimpleNamespace(address=None, workers=[])

    def start(*args) -> subprocess.Popen:
        proc = subprocess.Popen([*DASK, *map(str, args)], cwd=work, stdout=log,
                                stderr=subprocess.STDOUT)
        procs.append(proc)
        return proc

    def add_workers(n: int) -> None:
        for _ in range(n):
            i = len(cluster.workers)
            cluster.workers.append(start(
                "worker", cluster.address, "--nthreads", "1", "--no-nanny", "--host",
                "127.0.0.1", "--no-dashboard", "--name", f"w{i}", "--local-directory",
                work / f"w{i}"))

    cluster.add_workers = add_workers
    try:
        scheduler_file = work / "scheduler.json"
        start("scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
              "--scheduler-file", scheduler_file)
        wait_until(lambda: scheduler_file.is_file() and scheduler_file.stat().st_size > 0,
                   "the scheduler", procs=procs)
        cluster.address = json.loads(scheduler_file.read_text())["address"]
        assert cluster.address.startswith("tcp://127.0.0.1:")
        yield cluster
    finally:
        # the workers first, while their scheduler still answers: a worker whose scheduler
        # closes under it hangs in its own close until it is killed
        workers, scheduler = procs[1:], procs[:1]
        for group in (workers, scheduler):
            for proc in group:
                if proc.poll() is None:
                    proc.terminate()
            for proc in group:
                try:
                    proc.wait(timeout=15)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()
        log.close()


@pytest.fixture
def loopback_cluster(loopback_scheduler):
    """The scheduler with two workers, both registered."""
    from distributed import Client

    loopback_scheduler.add_workers(2)
    with Client(loopback_scheduler.address, timeout=30) as client:
        client.wait_for_workers(2, timeout=90)
    return loopback_scheduler


@pytest.fixture
def register_controller():
    """``register_controller(name, "module:factory")``: a plugin registered for this test only
    (:func:`drifteval.control.registry.register`), forgotten at its end."""
    from drifteval.control.registry import register, unregister

    names = []

    def add(name: str, target: str) -> None:
        register(name, target)
        names.append(name)

    yield add
    for name in names:
        unregister(name)
