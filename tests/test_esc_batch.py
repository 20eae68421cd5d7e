"""Campaigns run their device runs (the ESC) in batches, and nothing else changes: the
pool groups runs of one key into tasks of up to BATCH_LANES, host runs (the MPC) stay one per
task; rows are bit-identical between --jobs 2, --jobs 1 and a resume that groups the remaining
runs differently; a worker killed in a batch makes each of its runs worker_died and
--retry-failed reruns them; a batch past its limit ends its runs as timeout."""

import gc
import json
import signal
import time

import pandas as pd
import pytest

from drifteval.campaign.pool import Tasks, limit_text
from drifteval.campaign import runner
from drifteval.campaign.runner import batch_key
from drifteval.campaign.spec import load_campaign
from drifteval.campaign.expand import expand
from drifteval.sim.metrics import METRIC_COLUMNS
from tests.fault_plugins import DIE_ONCE_MARKER
from tests.helpers import rows, run_cli, write_spec

METRICS = [m for m in METRIC_COLUMNS if m != "wall_time_s"]


def test_tasks_batch_device_runs_by_key_and_send_host_runs_alone():
    # runs as (name, key): key None = a host run
    stream = [("m0", None), ("a0", "a"), ("b0", "b"), ("m1", None), ("a1", "a"), ("a2", "a"),
              ("b1", "b"), ("a3", "a"), ("m2", None), ("b2", "b")]
    keys = dict(stream)

    def tasks(**kw):
        return [[name for name in task] for task in Tasks([n for n, _ in stream],
                                                          key=keys.get, **kw)]

    # host runs go at once, in order; a full batch goes when its last run comes; the rest at
    # the end of the stream, the oldest key first
    assert tasks(lanes=3) == [["m0"], ["m1"], ["a0", "a1", "a2"], ["m2"], ["b0", "b1", "b2"],
                              ["a3"]]
    # at most `lookahead` runs wait: then the oldest key's runs go as they are
    assert tasks(lanes=3, lookahead=3) == [["m0"], ["m1"], ["a0", "a1"], ["b0", "b1"], ["m2"],
                                           ["a2", "a3"], ["b2"]]
    every = sorted(n for task in tasks(lanes=2) for n in task)
    assert every == sorted(n for n, _ in stream)
    source = Tasks(["x"], key=lambda s: None)
    source.requeue(["y", "z"])
    assert list(source) == [["y", "z"], ["x"]]
    assert limit_text(12.0, ["r"]) == "the 12 s limit"
    assert limit_text(12.0, ["r"] * 8) == "the 96 s limit of its batch of 8 runs (12 s each)"


def test_the_batch_key_batches_the_esc_by_speed_and_not_the_mpc(tmp_path):
    spec = write_spec(tmp_path / "c.toml", sets=2, speeds=(20, 25), controllers=("esc", "mpc"))
    runs = expand(load_campaign(spec))
    keys = {(r.controller, r.v_ref_mps, r.ice_set): batch_key(r) for r in runs}
    assert all(k is None for (c, _, _), k in keys.items() if c == "mpc")
    assert keys["esc", 20.0, 0] == keys["esc", 20.0, 1] != keys["esc", 25.0, 0] is not None
    tasks = list(Tasks(runs))
    assert sorted(len(t) for t in tasks) == [1, 1, 1, 1, 2, 2]
    assert all({r.controller for r in t} == {"esc"} for t in tasks if len(t) > 1)


def test_the_batch_key_is_memoised_apart_from_the_ice_and_equals_the_built_key(tmp_path):
    spec = write_spec(tmp_path / "c.toml", sets=4, speeds=(20, 25), controllers=("esc", "mpc"))
    runs = expand(load_campaign(spec))
    runner._KEYS.clear()
    keys = [batch_key(r) for r in runs]
    # one entry per controller and speed: runs that differ only in their ice share it
    assert len({r.patches[0]["length_m"] for r in runs}) == 4
    assert len(runner._KEYS) == 4
    # and the memo gives what building each run's controller gives
    assert keys == [runner._batch_key(r) for r in runs]


def test_an_esc_and_mpc_campaign_is_bit_identical_for_jobs_2_jobs_1_and_a_resume(tmp_path):
    spec = write_spec(tmp_path / "c.toml", sets=3, speeds=(20, 25), controllers=("esc", "mpc"),
                      distance_m=100)  # 6 ESC runs (batches by speed), 6 MPC runs
    two, resumed = tmp_path / "two", tmp_path / "resumed"
    result = run_cli("run", spec, "--results", two, "--jobs", 2)
    assert result.exit_code == 0, result.output
    # --jobs 1, stopped after 5 runs (MPC first, then a part of the ESC), then resumed: the ESC
    # runs left are grouped in other batches than above
    result = run_cli("run", spec, "--results", resumed, "--jobs", 1, "--max-runs", 5)
    assert result.exit_code == 0, result.output
    result = run_cli("resume", resumed / "c", "--jobs", 1, "--allow-code-change")  # others edit
    assert result.exit_code == 0, result.output

    columns = ["run_id", "controller", "v_ref_mps", "ice_set", "status", "message", *METRICS]
    a, b = rows(two / "c"), rows(resumed / "c")
    assert len(a) == len(b) == 12 and (a.status == "ok").all()
    pd.testing.assert_frame_equal(a[columns], b[columns], check_exact=True)
    # the ESC runs of one speed ran as one task (one start, one worker, the wall time shared)
    esc = a[a.controller == "esc"].groupby("v_ref_mps")
    assert (esc.started_at.nunique() == 1).all() and (esc.worker_pid.nunique() == 1).all()
    assert (esc.wall_time_s.nunique() == 1).all()
    assert a[a.controller == "mpc"].started_at.nunique() == 6  # one task per MPC run


def test_the_progress_counts_every_busy_worker(tmp_path, register_controller):
    # a worker gets its next run before the results of its last are stored, so while runs are
    # left the log says both workers are running (a count taken in between would say 1)
    register_controller("host_esc", "tests.fault_plugins:make_host_esc")
    spec = write_spec(tmp_path / "c.toml", sets=4, speeds=(20, 25), controllers=("host_esc",),
                      distance_m=60)
    result = run_cli("run", spec, "--results", tmp_path / "r", "--jobs", 2)
    assert result.exit_code == 0, result.output
    lines = [line for line in result.stderr.splitlines() if " done, " in line and "] " in line]
    counts = {int(line.split("/")[0].split()[-1]): int(line.split(" running")[0].split()[-1])
              for line in lines}
    assert counts and all(running == min(2, 8 - done) for done, running in counts.items()), lines


def test_a_worker_killed_in_a_batch_fails_its_runs_and_retry_failed_reruns_them(tmp_path,
                                                                              monkeypatch, register_controller):
    register_controller("esc_die_in_worker",
                        "tests.fault_plugins:make_esc_die_in_worker")
    marker = tmp_path / "died"
    monkeypatch.setenv(DIE_ONCE_MARKER, str(marker))
    spec = write_spec(tmp_path / "c.toml", sets=3, speeds=(20, 25),
                      controllers=("esc_die_in_worker",))  # two batches of 3
    res = tmp_path / "r"
    result = run_cli("run", spec, "--results", res, "--jobs", 2)
    assert result.exit_code == 0, result.output  # the campaign went on
    frame = rows(res / "c")
    died = frame[frame.status != "ok"]
    assert len(frame) == 6 and len(died) == 3 and (died.status == "worker_died").all()
    assert died.v_ref_mps.nunique() == 1  # the runs of the one batch
    pid = int(marker.read_text())
    assert set(died.worker_pid) == {pid}
    message = died.message.iloc[0]
    assert f"(pid {pid}) was killed by SIGKILL (9)" in message
    assert message.endswith("during its batch of 3 runs")

    result = run_cli("run", spec, "--results", res, "--jobs", 2, "--retry-failed")
    assert result.exit_code == 0, result.output
    assert "6 runs, 6 done (3 failed, to retry), 3 to run" in result.stderr
    clean = run_cli("run", spec, "--results", tmp_path / "clean", "--jobs", 1)  # nobody dies
    assert clean.exit_code == 0, clean.output
    columns = ["run_id", "status", "message", *METRICS]
    pd.testing.assert_frame_equal(rows(res / "c")[columns], rows(tmp_path / "clean" / "c")[columns],
                                  check_exact=True)


@pytest.mark.parametrize("jobs", [2, 1])
def test_a_batch_past_its_limit_ends_its_runs_as_timeout(tmp_path, jobs):
    # 2 ESC runs per batch, 10 ms each: no batch (thousands of plant steps per lane) makes it
    spec = write_spec(tmp_path / "c.toml", sets=2, speeds=(20,))
    result = run_cli("run", spec, "--results", tmp_path / "r", "--jobs", jobs,
                     "--run-timeout", 0.01)
    assert result.exit_code == 0, result.output
    frame = rows(tmp_path / "r" / "c")
    assert len(frame) == 2 and (frame.status == "timeout").all()
    assert frame.message.str.contains(
        "no result within the 0.02 s limit of its batch of 2 runs \\(0.01 s each\\)").all()
    table = json.loads(run_cli("table", tmp_path / "r" / "c", "--format", "json").stdout)
    assert sum(r["n_failed"] for r in table) == 2


def test_a_remote_task_returns_timeout_rows_past_the_limit(tmp_path, register_controller):
    """The Dask task's own limit, in this process: a run that hangs comes back as a
    ``timeout`` row after the limit, the one a local pool writes."""
    from drifteval.campaign.pool import run_task_remotely
    from drifteval.control.registry import registered

    register_controller("sleepy", "tests.fault_plugins:make_sleepy")
    spec = write_spec(tmp_path / "c.toml", sets=1, speeds=(20,), controllers=("sleepy",))
    (run,) = expand(load_campaign(spec))
    t0 = time.monotonic()
    (result,) = run_task_remotely([run], registered(), 3.0)
    assert 3.0 <= time.monotonic() - t0 < 10.0
    assert result.row["status"] == "timeout" and result.trace is None
    assert result.row["message"].startswith("no result within the 3 s limit: stopped")
    assert result.row["wall_time_s"] >= 3.0


@pytest.mark.skipif(not hasattr(signal, "setitimer"), reason="needs SIGALRM")
@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")  # the dropped one
def test_an_alarm_swallowed_by_a_gc_callback_comes_again():
    """A ``--jobs 1`` run's time limit is a SIGALRM raising RunTimeout; where the raise lands in
    a gc callback (JAX has one) Python drops it, so the alarm must repeat until one lands."""
    from drifteval.campaign.pool import RunTimeout, raise_timeout

    landed = []

    def slow_callback(phase, info):
        if phase == "start" and not landed:
            landed.append(True)
            t_end = time.perf_counter() + 0.05
            while time.perf_counter() < t_end:  # the first alarm (10 ms) lands in here
                pass

    previous = signal.signal(signal.SIGALRM, raise_timeout)
    caught = False
    try:
        gc.callbacks.append(slow_callback)
        signal.setitimer(signal.ITIMER_REAL, 0.01)
        gc.collect()  # the RunTimeout raised in the callback is dropped
        gc.callbacks.remove(slow_callback)
        t_end = time.perf_counter() + 1.0
        while time.perf_counter() < t_end:
            pass
    except RunTimeout:
        caught = True
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)
        if slow_callback in gc.callbacks:
            gc.callbacks.remove(slow_callback)
    assert landed and caught
