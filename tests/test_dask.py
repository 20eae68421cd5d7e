"""A campaign on a real Dask cluster on loopback (`dask scheduler` and two `dask worker`
processes) gives the rows of the local pool, bit for bit, also when a worker is killed with
SIGKILL in the middle of a run: the scheduler reruns its run elsewhere and the parent stores it
once. Workers are set up by the plugin (compilation cache, float64, core pinning), must run the
parent's code, and the CLI refuses bad executor options in one line."""

import os
import signal
import subprocess
import time
from pathlib import Path

import pandas as pd
import pyarrow.parquet as pq
import pytest

pytest.importorskip("distributed")

from drifteval.campaign.store import CampaignStore
from tests.helpers import DRIFTEVAL, rows, run_cli, wait_until, write_spec

# Provenance: where and when a run ran, not what it computed.
PROVENANCE = ["host", "worker_pid", "worker_core", "worker_core_shared", "started_at",
              "wall_time_s", "batch_size", "batch_id"]


def _traces(folder: Path) -> dict[str, pd.DataFrame]:
    store = CampaignStore(folder)
    return {i: pq.read_table(store.trace_path(i)).replace_schema_metadata(None).to_pandas()
            for i in sorted(store.done_ids())}


@pytest.mark.slow
def test_a_campaign_on_a_loopback_cluster_equals_the_local_pool_bit_for_bit(tmp_path,
                                                                          loopback_cluster):
    from distributed import Client

    from drifteval._jax import cache_dir

    # 9 ESC runs in batches by speed: after the first launch's 2, the resumed launch has 3
    # batches for 2 workers, so one is still running when the first batch's rows appear
    spec = write_spec(tmp_path / "c.toml", sets=3, speeds=(15, 20, 25), distance_m=600)
    on_dask, local = tmp_path / "dask", tmp_path / "local"
    dask_options = ["--executor", "dask", "--scheduler", loopback_cluster.address,
                    "--jax-cache", cache_dir()]

    # a first launch on the cluster stops after 2 runs; the next one resumes it
    result = run_cli("run", spec, "--results", on_dask, "--max-runs", 2, *dask_options)
    assert result.exit_code == 0, result.output
    store = CampaignStore(on_dask / "c")
    first_two = store.done_ids()
    assert len(first_two) == 2

    observer = Client(loopback_cluster.address, timeout=30)
    # --allow-code-change: the sources may be edited between the two launches (not under test)
    proc = subprocess.Popen([*DRIFTEVAL, "run", str(spec), "--results", str(on_dask),
                             *map(str, dask_options), "--allow-code-change"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        wait_until(lambda: len(store.done_ids()) > 2, "a run of the resumed launch", timeout_s=120,
              procs=[proc])
        # SIGKILL a worker in the middle of a run
        # (a lambda: cloudpickle sends it by value, the workers cannot import this module)
        states = observer.run(lambda dask_worker: (os.getpid(),
                                                   dask_worker.state.executing_count))
        busy = [pid for pid, n in states.values() if n > 0]
        assert busy, "no worker was running a run"
        victim = next(w for w in loopback_cluster.workers if w.pid == busy[0])
        victim.send_signal(signal.SIGKILL)
        killed_at = pd.Timestamp.now(tz="UTC")
        n_at_kill = len(store.done_ids())
        stdout, stderr = proc.communicate(timeout=180)
    finally:
        observer.close()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, stderr
    assert victim.wait(timeout=10) == -signal.SIGKILL
    assert n_at_kill < 9, "the kill came too late: every run had finished"
    assert "dask: 2 worker(s), 2 thread(s)" in stderr and "7/7 done" in stderr

    result = run_cli("run", spec, "--results", local, "--jobs", 2)
    assert result.exit_code == 0, result.output

    on_cluster, on_pool = rows(on_dask / "c"), rows(local / "c")
    assert len(on_cluster) == 9 and (on_cluster.status == "ok").all()
    assert list(on_cluster.columns) == list(on_pool.columns)
    pd.testing.assert_frame_equal(on_cluster.drop(columns=PROVENANCE),
                                  on_pool.drop(columns=PROVENANCE), check_exact=True)
    traces_cluster, traces_pool = _traces(on_dask / "c"), _traces(local / "c")
    assert traces_cluster.keys() == traces_pool.keys()
    for run_id, frame in traces_cluster.items():
        pd.testing.assert_frame_equal(frame, traces_pool[run_id], check_exact=True)

    # the rows came from the two cluster workers; the killed one finished nothing after the kill
    pids = {w.pid for w in loopback_cluster.workers}
    assert set(on_cluster.worker_pid) <= pids
    after_kill = on_cluster[on_cluster.started_at + pd.to_timedelta(on_cluster.wall_time_s,
                                                                   unit="s") > killed_at]
    assert victim.pid not in set(after_kill.worker_pid)
    # one-thread workers were pinned by the set-up plugin, each to its own core
    pinned = on_cluster[on_cluster.worker_core_shared == False]  # noqa: E712
    cores = pinned.groupby("worker_pid").worker_core.agg(set)
    assert all(len(c) == 1 for c in cores) and len(set.union(set(), *cores)) == len(cores)
    assert on_cluster.worker_core.notna().all()


def test_workers_are_set_up_by_the_plugin(tmp_path, loopback_cluster):
    from distributed import Client
    from joblib.parallel import get_active_backend

    from drifteval.campaign.pool.dask import dask_parallel, worker_info

    cache = tmp_path / "jax-cache"
    logs: list[str] = []
    with dask_parallel(loopback_cluster.address, jobs=1, jax_cache=cache,
                       log=logs.append) as n_threads:
        assert n_threads == 2
        assert type(get_active_backend()[0]).__name__ == "DaskDistributedBackend"
        with Client(loopback_cluster.address, timeout=30) as client:
            infos = client.run(worker_info)
            profiling = client.run(lambda dask_worker: "profile" in dask_worker.periodic_callbacks)
    assert type(get_active_backend()[0]).__name__ != "DaskDistributedBackend"
    assert {info["pid"] for info in infos.values()} == {w.pid for w in loopback_cluster.workers}
    assert all(info["jax_cache"] == str(cache.resolve()) for info in infos.values())
    assert cache.is_dir()
    assert all(info["core"] is not None for info in infos.values())
    assert not any(profiling.values())  # the stack sampler would slow the runs down
    assert any(line.startswith("dask: 2 worker(s), 2 thread(s)") for line in logs)


def test_workers_with_other_code_are_refused():
    from drifteval.campaign.pool.dask import check_workers, environment

    mine = environment()
    same = {"tcp://127.0.0.1:1": {"host": "a", "environment": dict(mine)}}
    assert check_workers(same) == []
    other = {"tcp://127.0.0.1:2": {"host": "b", "environment": {**mine, "jax": "0.0.1"}}}
    (problem,) = check_workers(other)
    assert "tcp://127.0.0.1:2 on b" in problem and "jax 0.0.1" in problem


def test_bad_executor_options_are_one_line_errors(tmp_path, monkeypatch):
    import drifteval.campaign.pool.dask as dask_pool

    spec = write_spec(tmp_path / "c.toml", sets=1, speeds=(20,))
    res = tmp_path / "results"
    cases = [
        (["--executor", "spark"], "--executor must be one of local, dask"),
        (["--scheduler", "tcp://127.0.0.1:8786"], "--scheduler needs the executor dask"),
        (["--jax-cache", tmp_path], "--jax-cache needs the executor dask"),
        (["--executor", "dask", "--scheduler", "127.0.0.1:8786"], "like tcp://HOST:PORT"),
    ]
    for options, message in cases:
        result = run_cli("run", spec, "--results", res, *options)
        assert result.exit_code == 2 and message in result.output, result.output
        assert not res.exists()
    monkeypatch.setattr(dask_pool, "CONNECT_TIMEOUT_S", 1.0)
    result = run_cli("run", spec, "--results", res, "--executor", "dask", "--scheduler",
                     "tcp://127.0.0.1:9")
    assert result.exit_code == 2, result.output
    assert "cannot reach a Dask scheduler at tcp://127.0.0.1:9" in result.output
    assert "Traceback" not in result.output


@pytest.mark.slow
def test_workers_that_join_later_take_part(tmp_path, loopback_scheduler):
    spec = write_spec(tmp_path / "c.toml", sets=5, speeds=(20, 25), distance_m=600)  # 10 runs
    proc = subprocess.Popen([*DRIFTEVAL, "run", str(spec), "--results", str(tmp_path / "r"),
                             "--executor", "dask", "--scheduler", loopback_scheduler.address],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        head = []  # the launch finds no worker and waits
        while not head or not head[-1].startswith("dask: waiting up to"):
            head.append(proc.stderr.readline())
            assert head[-1], "".join(head)
        loopback_scheduler.add_workers(2)
        stdout, stderr = proc.communicate(timeout=180)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, stderr
    frame = rows(tmp_path / "r" / "c")
    assert len(frame) == 10 and (frame.status == "ok").all()
    assert set(frame.worker_pid) == {w.pid for w in loopback_scheduler.workers}


@pytest.mark.slow
def test_a_run_whose_dask_worker_dies_is_worker_died_and_retry_failed_reruns_it(tmp_path,
                                                                               monkeypatch, register_controller):
    """The end state of a killed worker is the local pool's: the scheduler may retry the run
    (``allowed-failures``); once it gives up (KilledWorker), the run is a ``worker_died`` row, the
    campaign goes on, and --retry-failed reruns it."""
    import dask

    from tests.fault_plugins import DIE_ONCE_MARKER

    register_controller("esc_die_once", "tests.fault_plugins:make_esc_die_once")
    marker = tmp_path / "died"
    monkeypatch.setenv(DIE_ONCE_MARKER, str(marker))
    spec = write_spec(tmp_path / "c.toml", sets=2, controllers=("esc_die_once",))  # 4 runs
    res = tmp_path / "r"
    # the LocalCluster's scheduler runs in this process: no retry of a task whose worker died
    with dask.config.set({"distributed.scheduler.allowed-failures": 0}):
        result = run_cli("run", spec, "--results", res, "--executor", "dask", "--jobs", 2)
    assert result.exit_code == 0, result.output
    frame = rows(res / "c")
    died = frame[frame.status != "ok"]
    # the scheduler queues a task on a worker ahead of time; with no retries allowed, the one
    # queued behind the dying run fails with it (KilledWorker names both): 1 or 2 such rows
    assert len(frame) == 4 and set(died.status) == {"worker_died"} and 1 <= len(died) <= 2
    assert "KilledWorker" in died.message.iloc[0] and marker.exists()
    result = run_cli("run", spec, "--results", res, "--executor", "dask", "--jobs", 2,
                     "--retry-failed")
    assert result.exit_code == 0, result.output
    clean = run_cli("run", spec, "--results", tmp_path / "clean", "--jobs", 1)
    assert clean.exit_code == 0, clean.output
    assert run_cli("table", res / "c", "--format", "json").stdout == \
        run_cli("table", tmp_path / "clean" / "c", "--format", "json").stdout
    pd.testing.assert_frame_equal(rows(res / "c").drop(columns=PROVENANCE),
                                  rows(tmp_path / "clean" / "c").drop(columns=PROVENANCE),
                                  check_exact=True)


def test_a_hanging_run_on_dask_ends_as_timeout_and_the_others_go_on(tmp_path, register_controller):
    """The per-run limit holds on a cluster too: the task runs in a thread of its
    own and, past the limit, comes back as the local pool's ``timeout`` row; the campaign goes
    on and ends."""
    register_controller("sleepy", "tests.fault_plugins:make_sleepy")
    spec = write_spec(tmp_path / "c.toml", sets=1, speeds=(20,), controllers=("sleepy", "esc"))
    t0 = time.monotonic()
    result = run_cli("run", spec, "--results", tmp_path / "r", "--executor", "dask", "--jobs", 2,
                     "--run-timeout", 12)  # ESC: ~1 s a run; slack for a loaded machine
    assert result.exit_code == 0, result.output
    assert time.monotonic() - t0 < 120
    frame = rows(tmp_path / "r" / "c").set_index("controller")
    assert frame.loc["esc", "status"] == "ok"
    assert frame.loc["sleepy", "status"] == "timeout"
    assert frame.loc["sleepy", "message"].startswith("no result within the 12 s limit: stopped")
    assert 12.0 <= frame.loc["sleepy", "wall_time_s"] < 40.0
    status = run_cli("status", tmp_path / "r" / "c").stdout
    assert "2 of 2 runs done (ok 1, timeout 1), 0 left" in status
