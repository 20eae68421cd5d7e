"""The closed loop's parts say what they hand each other: a period's packed vectors read by name
(:class:`drifteval.sim.period.PeriodEnd`), a device trace row's columns named once, the
deprecated ``run(params=)`` warns and gives the run of the car it names, and the loop's
functions stay short enough to read as named steps."""

import ast
import dataclasses
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from drifteval.scenario.scenarios import make_scenario
from drifteval.sim import closed_loop, device_loop, host_loop, metrics, period
from drifteval.sim.outcome import LOOP_COLUMNS
from drifteval.vehicle import double_track as dt
from drifteval.vehicle import single_track as st

ROOT = Path(__file__).resolve().parent.parent / "drifteval"
SHORT = dict(distance_m=40.0)


def test_a_period_end_is_read_by_name_from_the_packed_vectors():
    n_cars, n_mu = 2, 8
    moved = np.concatenate([np.arange(n_cars * dt.NX, dtype=float), [period.HIT, 7.0]])
    view = np.arange(st.NX + n_mu + dt.NX + metrics.N_ACC, dtype=float) + 100.0
    meas = np.arange(dt.NX + st.NX + 3 * dt.NU, dtype=float) + 200.0
    end = period.PeriodEnd.unpack(n_cars, moved, view, np.zeros(3), meas)
    assert end.x.shape == (n_cars, dt.NX) and end.x[1, 0] == dt.NX
    assert (end.code, end.i_stop) == (period.HIT, 7)
    assert end.view.x_st.tolist() == list(100.0 + np.arange(st.NX))
    assert end.view.mu.shape == (n_cars, 4) and end.view.mu[0, 0] == 100.0 + st.NX
    assert end.view.xdot_other.shape == (dt.NX,)
    assert end.view.acc.shape == (metrics.N_ACC,) and end.view.acc[-1] == view[-1]
    assert end.measured.x_plant[0] == 200.0 and end.measured.x_st[0] == 200.0 + dt.NX
    assert end.measured.u_applied.shape == end.u_stop.shape == end.u_now.shape == (dt.NU,)
    assert end.u_now[-1] == meas[-1] and end.u_stop[-1] == meas[-1 - dt.NU]
    alone = period.PeriodEnd.unpack(1, np.append(moved[: dt.NX], [period.RUNNING, 0.0]),
                                    view[: st.NX + 4 + metrics.N_ACC])
    assert alone.x.shape == (1, dt.NX) and alone.code == period.RUNNING
    assert alone.view.xdot_other is None and alone.measured is alone.u_stop is None


def test_the_host_reads_a_real_period_of_the_plant():
    scenario = make_scenario("s2", 20.0, **SHORT)
    program = host_loop._Program(scenario)
    cars, others = host_loop._initial_cars(scenario)
    assert others == [] and not program.looped
    acc = program.start(cars)
    n_states = metrics.ACC_FIELDS.index("n_states")
    # the sensed single-track state is the plant state's image, the frictions snow's
    x_st = np.asarray(dt.to_single_track(scenario.vehicle, cars.x[0]))
    np.testing.assert_allclose(cars.x_st, x_st, rtol=1e-12, atol=1e-12)
    assert cars.mu.shape == (1, 4) and acc[n_states] == 1.0
    end = program.period(cars, np.stack([cars.u, cars.u]), acc, 0)
    assert end.code == period.RUNNING and end.measured is None
    assert end.view.acc[n_states] == 1.0 + program.n_sub
    # one period at about 20 m/s moves the car about 20 m/s * 20 ms along the road
    ds = end.x[0, dt.IS] - cars.x[0, dt.IS]
    assert ds == pytest.approx(20.0 * program.dt_period, rel=0.05)


def test_a_device_trace_row_is_tiled_by_its_named_columns():
    for n_info, looped in ((0, False), (3, False), (5, True)):
        cols = device_loop._RowColumns.of(n_info, looped)
        parts = [cols.x, cols.x_st, cols.u, cols.mu, cols.info, cols.loop]
        assert cols.t == 0 and parts[0].start == 1 and parts[-1].stop == cols.n
        assert all(a.stop == b.start for a, b in zip(parts, parts[1:]))
        sizes = [p.stop - p.start for p in parts]
        assert sizes == [dt.NX, st.NX, dt.NU, 4, n_info, len(LOOP_COLUMNS) if looped else 0]


def test_the_metric_limits_are_the_tail_of_the_period_limits():
    lim = np.arange(len(period._LIMITS), dtype=float)
    names = period._LIMITS[period.METRIC_LIMITS]
    assert names == metrics.LIMIT_FIELDS
    assert lim[period.METRIC_LIMITS].tolist() == [period._LIMITS.index(n) for n in names]


def _same_metrics(a: dict, b: dict) -> bool:
    """The same keys and values (NaN equal to NaN), the wall time aside."""
    keys = set(a) - {"wall_time_s"}
    return keys == set(b) - {"wall_time_s"} and all(
        a[k] == b[k] or (isinstance(a[k], float) and np.isnan(a[k]) and np.isnan(b[k]))
        for k in keys)


def test_run_params_is_deprecated_and_gives_the_run_of_the_car_it_names():
    scenario = make_scenario("s2", 20.0, **SHORT)
    heavier = dataclasses.replace(scenario.vehicle, m=scenario.vehicle.m + 200.0)
    with pytest.warns(DeprecationWarning, match=r"^`run\(params=\.\.\.\)` is deprecated since "
                      r"drifteval 0\.1\.0 and will be removed in 0\.2\.0; use "
                      r"`run\(scenario\.replace\(vehicle=params\), \.\.\.\)` instead\.$"):
        old = closed_loop.run(scenario, "esc", params=heavier)
    new = closed_loop.run(scenario.replace(vehicle=heavier), "esc")
    assert _same_metrics(old.metrics, new.metrics)
    pd.testing.assert_frame_equal(old.trace, new.trace, check_exact=True)
    assert (old.status, old.message) == (new.status, new.message)
    # and the car it names is the one simulated: not the scenario's own
    own = closed_loop.run(scenario, "esc")
    assert own.trace["V_mps"].tolist() != new.trace["V_mps"].tolist()


def test_run_without_params_does_not_warn(recwarn):
    closed_loop.run(make_scenario("s2", 20.0, **SHORT), "esc", trace_every=0)
    assert not [w for w in recwarn if issubclass(w.category, DeprecationWarning)
                and "params" in str(w.message)]


def _long_functions(path: Path, limit: int) -> list[str]:
    tree = ast.parse(path.read_text())
    return [f"{path.relative_to(ROOT.parent)}:{node.lineno} {node.name}"
            for node in ast.walk(tree)
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef))
            and node.end_lineno - node.lineno + 1 > limit]


def test_the_closed_loop_reads_as_named_steps():
    """No function of the simulation layer or of ``drifteval simulate`` is over 80 lines, and the
    command's module stays within the command modules' 300 lines."""
    files = sorted((ROOT / "sim").glob("*.py")) + [ROOT / "cli" / "simulate.py"]
    assert [f for path in files for f in _long_functions(path, 80)] == []
    assert len((ROOT / "cli" / "simulate.py").read_text().splitlines()) <= 300

