"""Run statuses are one StrEnum (drifteval.sim.status.RunStatus): every status a row can hold,
the old module-level names as its members, and stored (Parquet, JSON) as plain strings."""

import json
import re
import subprocess
import sys
from datetime import datetime, timezone
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from drifteval.campaign import aggregate, store
from drifteval.campaign.expand import expand
from drifteval.campaign.runner import RunResult, config_columns
from drifteval.campaign.spec import parse_campaign
from drifteval.scenario.scenarios import make_scenario
from drifteval.sim import closed_loop
from drifteval.sim.status import CLOSED_LOOP, LOST, RunStatus
from tests.helpers import TWO_RUN_SPEC

DOC = (Path(__file__).resolve().parent.parent / "docs" / "interfaces.md").read_text()


def test_the_enum_holds_every_documented_status_as_its_plain_string():
    documented = re.search(r"^\| `status, message, error` \| (.*) \|$", DOC, flags=re.M).group(1)
    assert {m.value for m in RunStatus} == set(re.findall(r"`([a-z_]+)`", documented))
    assert set(CLOSED_LOOP) | set(LOST) == set(RunStatus) and not set(CLOSED_LOOP) & set(LOST)
    for member in RunStatus:
        assert isinstance(member, str) and member == member.value
        assert str(member) == f"{member}" == member.value and type(str(member)) is str
        assert json.dumps({"status": member}) == json.dumps({"status": member.value})


def test_the_old_names_are_members_of_the_enum():
    assert closed_loop.STATUSES == ("ok", "diverged", "error", "solver_failed", "void")
    assert all(isinstance(s, RunStatus) for s in closed_loop.STATUSES)
    assert store.TIMEOUT is RunStatus.TIMEOUT and store.WORKER_DIED is RunStatus.WORKER_DIED
    assert aggregate.LOST_STATUSES == ("worker_died", "timeout")
    assert "'worker_died', 'timeout'" in aggregate._sql_list(aggregate.LOST_STATUSES)


def test_an_outcome_has_a_member_and_its_metrics_the_plain_string():
    out = closed_loop.run(make_scenario("s2", 20.0, distance_m=40.0), "esc")
    assert out.status is RunStatus.OK
    assert type(out.metrics["status"]) is str and out.metrics["status"] == "ok"


def test_a_stored_row_and_trace_hold_the_status_as_a_plain_string(tmp_path):
    run = expand(parse_campaign(TWO_RUN_SPEC))[0]
    row = config_columns(run)
    message = "no result within the 1 s limit: stopped"
    # as the pool writes a run that gave no result of its own: the member itself in the row
    row.update(status=RunStatus.TIMEOUT, message=message, error=message, host="h",
               worker_pid=1, worker_core=None, worker_core_shared=None,
               started_at=datetime.now(timezone.utc), wall_time_s=1.0, drifteval_version="0")
    folder = store.CampaignStore(tmp_path / "st")
    trace = closed_loop.run(run.scenario, "esc").trace
    folder.write_result(RunResult(run_id=run.run_id, row=row, trace=trace), run,
                        spec_hash="abc", git_commit=None)
    table = pq.read_table(folder.run_path(run.run_id))
    assert table.schema.field("status").type == pa.string()
    (value,) = table["status"].to_pylist()
    assert type(value) is str and value == "timeout"
    stored = closed_loop.read_trace(folder.trace_path(run.run_id))[0].attrs["metrics"]
    assert type(stored["status"]) is str and stored["status"] == "timeout"


def test_the_status_module_imports_no_jax():
    code = "import sys, drifteval.sim.status; sys.exit('jax' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0
