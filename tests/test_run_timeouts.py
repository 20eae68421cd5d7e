"""A run's time limit (``--run-timeout``, ``[campaign] run_timeout_s``) in an in-process
(--jobs 1) campaign: a limit of a microsecond gives ``timeout`` rows and the launch ends normally
(not by its own SIGALRM); the alarm raises only inside a task; a task that swallows the timeout
and returns late is still a timeout; and a process imports what a run needs before its first
limit is armed. The pools' own limits (a hanging worker) are tests/test_faults.py's."""

import signal
import subprocess
import sys
from pathlib import Path

import pytest

from tests.helpers import DRIFTEVAL, rows, write_spec


def test_a_run_timeout_of_a_microsecond_gives_timeout_rows(tmp_path):
    # ESC runs in one batch and host-side runs one task each: an alarm per task, each due at once
    spec = write_spec(tmp_path / "c.toml", sets=2, speeds=(20,),
                      controllers=("esc", "tests.fault_plugins:make_host_esc"))
    res = tmp_path / "r"
    proc = subprocess.run([*DRIFTEVAL, "run", str(spec), "--results", str(res), "--jobs", "1",
                           "--run-timeout", "0.000001"], capture_output=True, text=True,
                          timeout=300, cwd=Path(__file__).resolve().parents[1])
    # not 142, the launcher killed by its own SIGALRM
    assert proc.returncode == 0, (proc.returncode, proc.stderr[-2000:])
    frame = rows(res / "c")
    assert len(frame) == 4 and (frame.status == "timeout").all(), list(frame.message)
    assert frame.message.str.startswith("no result within the ").all()
    assert (res / "c" / "tables" / "summary.parquet").exists()


def test_the_alarm_raises_only_inside_the_task(monkeypatch):
    from drifteval.campaign.pool import inline

    previous = signal.signal(signal.SIGALRM, signal.SIG_IGN)  # the alarm raise_timeout re-arms
    alarm = inline._Alarm.__new__(inline._Alarm)  # its handler, without installing it
    alarm.fired = False
    try:
        alarm._handler(signal.SIGALRM, sys._getframe())  # a late alarm here: nothing raised
        assert not alarm.fired
        monkeypatch.setattr(inline, "run_task", lambda task, worker=False: alarm._handler(
            signal.SIGALRM, sys._getframe()))  # an alarm in the middle of a run
        with pytest.raises(inline.RunTimeout):
            inline._in_limit([])
        assert alarm.fired
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


def test_a_timeout_the_task_turned_into_an_error_is_still_a_timeout(monkeypatch):
    """JAX re-raises what interrupts a trace or a compilation as an error of its own: the
    task then returns error rows past its limit, which are a timeout, not its results."""
    import time

    from drifteval.campaign.pool import inline

    def swallowing(task, worker=False):
        t0 = time.perf_counter()
        while time.perf_counter() - t0 < 0.3:
            try:
                time.sleep(0.01)
            except inline.RunTimeout:  # as if converted: the task goes on and returns
                pass
        return ["its own result"]

    monkeypatch.setattr(inline, "run_task", swallowing)
    alarm = inline._Alarm()
    try:
        with pytest.raises(inline.RunTimeout):
            alarm.run([], 0.01)
        assert alarm.run([], 5.0) == ["its own result"]  # within its limit: its own result
    finally:
        alarm.close()


def test_a_process_is_prepared_before_its_first_limit_is_armed(monkeypatch, tmp_path):
    """A limit that interrupts the first run's imports half-way breaks JAX for the rest of the
    process ("Dialect namespace 'mhlo' is already registered" in every later run), so the
    runners import the simulator and JAX's lowering machinery before they arm a limit."""
    from drifteval.campaign.pool import inline, remote
    from drifteval.campaign.pool.signals import StopRequest

    code = ("import sys; from drifteval.campaign.runner import prepare_process; prepare_process();"
            "print(all(m in sys.modules for m in ('jaxlib.mlir.dialects.mhlo',"
            " 'drifteval.sim.closed_loop')))")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=120, cwd=Path(__file__).resolve().parents[1])
    assert proc.stdout.strip() == "True", proc.stderr[-1000:]
    events = []
    monkeypatch.setattr(inline, "prepare_process", lambda: events.append("prepare"))
    monkeypatch.setattr(remote, "prepare_process", lambda: events.append("prepare"))
    monkeypatch.setattr(inline._Alarm, "run", lambda self, task, limit: events.append("run") or [])
    monkeypatch.setattr(remote, "run_task", lambda task, worker=False: events.append("run") or [])
    monkeypatch.setattr(inline, "Tasks", lambda specs: [["a task"]])
    stop = StopRequest()
    try:
        inline.InlineRunner(5.0, stop).run([], lambda *a: None)
    finally:
        stop.restore()
    assert events == ["prepare", "run"]
    events.clear()
    remote.run_task_remotely(["a run"], {}, run_timeout_s=5.0)
    assert events == ["prepare", "run"]
