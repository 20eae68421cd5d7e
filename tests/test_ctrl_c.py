"""Ctrl-C during a campaign: the launch stops once the running task is stored, keeps every
finished run whole, writes the tables and says how to resume (exit code 130, one line), also
when the key is pressed while a finalizer runs, and when a second Ctrl-C comes while the tables
are written. Runs are ESC on 150-300 m."""

import os
import signal
import subprocess
import sys
import time

import pyarrow.parquet as pq
import pytest

from drifteval.campaign.expand import expand
from drifteval.campaign.spec import load_campaign
from drifteval.campaign.store import CampaignStore
from tests.helpers import wait_for_run_file, write_spec


def test_ctrl_c_keeps_finished_runs_and_says_how_to_resume(tmp_path):
    spec = write_spec(tmp_path / "c.toml", sets=8, distance_m=300)  # 16 ESC runs
    res = tmp_path / "results"
    # Python's Ctrl-C handler in the launcher even where the suite itself runs with SIGINT
    # ignored (a background job of a non-interactive shell), or Python would keep ignoring it;
    # set by the launcher itself, not by a preexec_fn, which would run Python in a fork of this
    # JAX-loaded process (a deadlock risk; Python warns of it)
    launcher = ("import signal; signal.signal(signal.SIGINT, signal.default_int_handler); "
                "from drifteval.cli import main; main()")
    proc = subprocess.Popen([sys.executable, "-c", launcher, "run", str(spec), "--results",
                             str(res), "--jobs", "2"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    wait_for_run_file(res / "c", proc)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    store = CampaignStore(res / "c")
    done = store.done_ids()
    assert proc.returncode == 130, err
    assert f"interrupted: {len(done)} runs done of 16, resume with: drifteval resume {res / 'c'}" \
        in err
    assert not store.lock_path.exists() and not list(store.folder.rglob(".*.tmp"))
    for run_id in done:  # every file that counts is complete
        assert pq.read_table(store.run_path(run_id)).num_rows == 1
    summary = pq.read_table(store.tables_dir / "summary.parquet").to_pandas()
    assert summary.n_done.sum() == len(done) < 16 and summary.n_expected.sum() == 16


class _InterruptInFinalizer:
    """Ctrl-C pressed while Python runs a finalizer (pyarrow's ParquetWriter.__del__ in the
    launcher, once): the KeyboardInterrupt is raised inside ``__del__`` and dropped."""

    def __del__(self):
        os.kill(os.getpid(), signal.SIGINT)
        for _ in range(10_000):  # the handler runs at a bytecode boundary, still in here
            pass


@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")  # the dropped one
@pytest.mark.parametrize("ignored", [False, True], ids=["sigint", "sigint-ignored"])
def test_ctrl_c_dropped_in_a_finalizer_still_stops_the_pool(tmp_path, monkeypatch, ignored):
    import io

    import drifteval.campaign.pool as pool
    import drifteval.campaign.pool.inline as inline
    from drifteval.campaign.runner import RunResult

    spec = write_spec(tmp_path / "c.toml", sets=4, speeds=(15, 20, 25))
    specs = list(expand(load_campaign(spec)))
    monkeypatch.setattr(inline, "run_task", lambda task, worker=False: [
        RunResult(run_id=s.run_id, row={"status": "ok"}, trace=None) for s in task])
    stored = []

    def on_result(result, spec):
        stored.append(result.run_id)
        if len(stored) == 1:
            if ignored:
                assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
                os.kill(os.getpid(), signal.SIGINT)
            else:
                _InterruptInFinalizer()  # dropped at once: "Exception ignored in ..."

    before = signal.signal(signal.SIGINT, signal.SIG_IGN if ignored else signal.default_int_handler)
    term = signal.getsignal(signal.SIGTERM)
    try:
        outcome = pool.run_pool(specs, jobs=1, on_result=on_result,
                                progress=pool.Progress(io.StringIO()))
        assert signal.getsignal(signal.SIGINT) is (
            signal.SIG_IGN if ignored else signal.default_int_handler)  # given back
        assert signal.getsignal(signal.SIGTERM) is term
    finally:
        signal.signal(signal.SIGINT, before)
    by_id = {s.run_id: s for s in specs}
    if ignored:  # an ignored SIGINT stays ignored: nothing stops the pool
        assert not outcome.interrupted and len(stored) == len(specs) == 12
    else:  # stopped once the task running when the key was pressed is stored: 4 runs at 15 m/s
        assert outcome.interrupted and len(stored) == outcome.n_done == 4
        assert {by_id[i].v_ref_mps for i in stored} == {15.0}


def test_defer_interrupts_notes_a_ctrl_c_and_gives_the_handler_back():
    from drifteval.campaign.pool import StopRequest, defer_interrupts

    before = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with defer_interrupts() as held:
            os.kill(os.getpid(), signal.SIGINT)
            for _ in range(10_000):  # the handler runs at a bytecode boundary
                pass
        assert held.requested
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
        # the pool's own handler, once it stops its workers: noted, not raised
        stop = StopRequest()
        stop.stopping = True
        os.kill(os.getpid(), signal.SIGINT)
        for _ in range(10_000):
            pass
        stop.restore()
        assert stop.requested
    finally:
        signal.signal(signal.SIGINT, before)


# The launcher of the test below: Python's Ctrl-C handler (the suite may run with SIGINT ignored,
# as the first test here says), and the summary's DuckDB work held open until the test says so:
# it touches WAITING once its tables' connection is open, then runs DuckDB queries (about 50 ms
# each: the second SIGINT lands in one, as in the query of a large campaign's summary) until
# SENT (the test sent it) and a little longer. A Python UDF would not do: DuckDB drops a
# KeyboardInterrupt raised inside one.
LAUNCHER = """
import signal, sys, time
from pathlib import Path
signal.signal(signal.SIGINT, signal.default_int_handler)
import drifteval.campaign.aggregate as aggregate
waiting, sent = Path(sys.argv.pop(1)), Path(sys.argv.pop(1))
connect = aggregate._connect

def held_connect(**tables):
    con = connect(**tables)
    if not waiting.exists():
        waiting.touch()
        t_end = None
        while t_end is None or time.monotonic() < t_end:
            con.execute("SELECT count(*) FROM range(20000000) t(x) WHERE x % 7 = 3").fetchall()
            if t_end is None and sent.exists():
                t_end = time.monotonic() + 0.5
    return con

aggregate._connect = held_connect
from drifteval.cli import main
main()
"""


@pytest.mark.parametrize("jobs", [2, 1])
def test_a_second_ctrl_c_while_the_tables_are_written_still_writes_them(tmp_path, jobs):
    # needs launch() to write the tables under pool.defer_interrupts (campaign/launch.py)
    spec = write_spec(tmp_path / "c.toml", sets=8, distance_m=300)  # 16 ESC runs
    res, waiting, sent = tmp_path / "results", tmp_path / "waiting", tmp_path / "sent"
    proc = subprocess.Popen([sys.executable, "-c", LAUNCHER, str(waiting), str(sent), "run",
                             str(spec), "--results", str(res), "--jobs", str(jobs)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        store = CampaignStore(res / "c")
        for wait_for in (lambda: store.runs_dir.is_dir() and any(store.runs_dir.iterdir()),
                         waiting.exists):
            t_end = time.monotonic() + 180.0
            while not wait_for():
                assert proc.poll() is None, proc.communicate()
                assert time.monotonic() < t_end, "the launch did not get there"
                time.sleep(0.02)
            proc.send_signal(signal.SIGINT)  # first: a run is stored; second: the tables
        sent.touch()
        out, err = proc.communicate(timeout=120)
    finally:
        proc.kill()
    done = store.done_ids()
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "Exception" not in err
    assert err.splitlines()[-1] == (f"interrupted: {len(done)} runs done of 16, resume with: "
                                    f"drifteval resume {res / 'c'}")
    summary = pq.read_table(store.tables_dir / "summary.parquet").to_pandas()
    assert summary.n_done.sum() == len(done) < 16 and summary.n_expected.sum() == 16
    assert (store.tables_dir / "summary.md").read_text().startswith("**c: Table I")
    assert not store.lock_path.exists() and not list(store.folder.rglob(".*.tmp"))
    for run_id in done:  # every stored run is whole
        assert pq.read_table(store.run_path(run_id)).num_rows == 1
