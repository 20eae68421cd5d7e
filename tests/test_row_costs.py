"""A row's cost is its own: a batched run's ``wall_time_s`` is its share of its call's wall time
(not the whole call's, repeated on every row of the batch), and ``batch_size`` / ``batch_id``
say which runs shared the call. Summed over rows, the wall times give the time the runs took."""

import dataclasses
import time

import pyarrow as pa
import pyarrow.parquet as pq

from drifteval.campaign import runner
from drifteval.campaign.expand import expand
from drifteval.campaign.spec import load_campaign
from drifteval.campaign.store import CampaignStore, fixed_type
from drifteval.control.esc import ESCController
from drifteval.scenario.scenarios import make_scenario
from drifteval.sim import closed_loop
from drifteval.sim.status import RunStatus
from tests.helpers import run_cli, write_spec


class HostESC(ESCController):
    """The ESC through the host loop (no device policy): a run simulated alone."""

    device_policy = None


def host_esc(scenario, **options):
    """Factory of :class:`HostESC` (a controller reference ``tests.test_row_costs:host_esc``)."""
    return HostESC(scenario.vehicle, **options)


def _specs(tmp_path, sets: int):
    spec = write_spec(tmp_path / "c.toml", sets=sets, speeds=(20,), distance_m=60)
    return expand(load_campaign(spec))


def _timed(fn, *args, **kwargs):
    t0 = time.perf_counter()
    out = fn(*args, **kwargs)
    return out, time.perf_counter() - t0


def test_a_batch_shares_its_call_among_its_runs_and_names_them():
    device = [make_scenario("s2", v, distance_m=60.0) for v in (20.0, 22.0, 25.0)]
    host = make_scenario("s2", 20.0, distance_m=60.0)
    prepared = [closed_loop.prepare(sc, "esc") for sc in device[:2]]
    prepared.append(closed_loop.prepare(host, HostESC(host.vehicle)))
    prepared.append(closed_loop.prepare(device[2], "esc"))
    outcomes, elapsed = _timed(closed_loop.run_prepared, prepared, trace_every=5)
    assert [o.status for o in outcomes] == [RunStatus.OK] * 4
    # the device runs were one call (padded to BATCH_LANES lanes), the host run one of its own
    assert [o.batch for o in outcomes] == [(0, 1, 3), (0, 1, 3), (2,), (0, 1, 3)]
    walls = [o.metrics["wall_time_s"] for o in outcomes]
    assert walls[0] == walls[1] == walls[3]  # an equal share of the call
    # a sum over the runs is about the time they took, not three times the batch's
    assert 0.8 * elapsed <= sum(walls) <= elapsed


def test_a_task_rows_add_up_to_its_wall_time_and_carry_their_batch(tmp_path):
    specs = _specs(tmp_path, sets=4)
    results, elapsed = _timed(runner.run_task, specs)
    rows = [r.row for r in results]
    assert [row["status"] for row in rows] == ["ok"] * 4
    assert all(type(row["status"]) is str for row in rows)  # a plain string, as stored
    assert [row["batch_size"] for row in rows] == [4] * 4
    assert {row["batch_id"] for row in rows} == {specs[0].run_id}
    walls = [row["wall_time_s"] for row in rows]
    assert len(set(walls)) == 1  # one call: one share each
    assert 0.9 * elapsed <= sum(walls) <= elapsed  # not four times the task's wall time


def test_a_mixed_task_gives_each_run_the_cost_of_its_own_call(tmp_path):
    a, b, c, d = _specs(tmp_path, sets=4)
    c = dataclasses.replace(c, controller="tests.test_row_costs:host_esc")  # alone on the host
    d = dataclasses.replace(d, controller="no-such-controller")  # fails before it runs
    results, elapsed = _timed(runner.run_task, [a, b, c, d])
    rows = {r.run_id: r.row for r in results}
    assert [rows[s.run_id]["status"] for s in (a, b, c, d)] == ["ok", "ok", "ok", "error"]
    assert [(rows[s.run_id]["batch_size"], rows[s.run_id]["batch_id"]) for s in (a, b, c, d)] == [
        (2, a.run_id), (2, a.run_id), (1, c.run_id), (1, d.run_id)]
    walls = {s.run_id: rows[s.run_id]["wall_time_s"] for s in (a, b, c, d)}
    assert walls[a.run_id] == walls[b.run_id]
    # the run that never ran costs only its share of the task's bookkeeping
    assert walls[d.run_id] < min(walls[a.run_id], walls[c.run_id])
    assert 0.9 * elapsed <= sum(walls.values()) <= elapsed


def test_a_campaign_stores_the_batch_columns_with_their_fixed_types(tmp_path):
    spec = write_spec(tmp_path / "c.toml", sets=3, speeds=(20,), distance_m=60)
    res = tmp_path / "results"
    t0 = time.perf_counter()
    result = run_cli("run", spec, "--results", res, "--jobs", 1)
    elapsed = time.perf_counter() - t0
    assert result.exit_code == 0, result.output
    assert fixed_type("batch_size") == pa.int64() and fixed_type("batch_id") == pa.string()
    store = CampaignStore(res / "c")
    table = store.read_rows()
    assert table.schema.field("batch_size").type == pa.int64()
    assert table.schema.field("batch_id").type == pa.string()
    frame = table.to_pandas()
    assert set(frame.batch_size) == {3} and frame.batch_id.nunique() == 1
    assert frame.batch_id.iloc[0] in set(frame.run_id)
    assert frame.wall_time_s.sum() <= elapsed
    one = pq.read_table(store.run_path(frame.run_id.iloc[0]))
    assert one.schema.field("status").type == pa.string()
