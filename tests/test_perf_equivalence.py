"""The fast paths compute what the reference paths compute.

- The closed loop's running metrics (accumulated on the device, never keeping the plant-rate
  history) equal :func:`drifteval.sim.metrics.state_metrics` over the full history of a
  re-simulation with the same commands, on S2 and on S3 (two cars, clearance, collision).
- The ESC in JAX equals the Python ESC step for step, and an ESC run on the device equals the
  same controller through the per-period host path, to round-off.
- A batch of device runs gives each run the bits it gets in any other batch; it agrees with
  single runs to round-off. Repeated runs are bit-identical.
- The per-period program's data comes in vectors XLA:CPU counts as small (so it runs on the
  calling thread), and XLA's thread pool has one thread in every drifteval process.
"""

import dataclasses
import os
import subprocess
import sys
import threading

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from drifteval.control.base import Measurement
from drifteval.control.esc import ESCController, ESCGains, make_esc
from drifteval.scenario.friction import IcePatch
from drifteval.scenario.scenarios import make_scenario
from drifteval import _pytree
from drifteval.sim import closed_loop, metrics, other_vehicle, plant, start
from drifteval.vehicle import double_track as dt
from drifteval.vehicle.params import LC500

STATE_KEYS = ("mean_abs_lat_err_m", "max_abs_lat_err_m", "max_abs_beta_deg", "max_off_road_m",
              "min_speed_mps", "distance_m", "sim_time_s", "min_clearance_m")
FLAGS = ("departed", "aborted", "collided")


class HostESC(ESCController):
    """The ESC through the per-period host path (no device policy), recording its commands."""

    device_policy = None

    def init(self, scenario):
        self.commands = []
        return super().init(scenario)

    def step(self, state, meas):
        cmd, state, info = super().step(state, meas)
        self.commands.append((np.array(cmd.u_start), np.array(cmd.u_end)))
        return cmd, state, info


def _resimulate(scenario, commands, commands_other=None):
    """The plant-rate history of ``commands`` (per period, clipped as the closed loop clips),
    integrated with the plant's own function and cut where a run stops; the other car too."""
    p = scenario.vehicle
    lo, hi = closed_loop.input_limits(p)
    n = int(round(scenario.control_period_s / plant.DT_PLANT_S))
    env = plant.make_env(scenario.road, scenario.friction)
    X = [closed_loop.initial_state(scenario)[None]]
    if commands_other is not None:
        env_o = plant.make_env(scenario.road, scenario.other.friction(scenario.friction.base_mu))
        X_o = [other_vehicle.initial_state(scenario)[None]]
    for k, (u0, u1) in enumerate(commands):
        Xk = np.asarray(plant.advance_trajectory(p, env, X[-1][-1], np.clip(u0, lo, hi),
                                                 np.clip(u1, lo, hi), n))
        stop = Xk[:, dt.IS] >= scenario.s_end_m
        stop |= np.abs(Xk[:, dt.IE]) > scenario.abort_lat_err_m
        if commands_other is not None:
            v0, v1 = commands_other[k]
            Xo = np.asarray(plant.advance_trajectory(p, env_o, X_o[-1][-1], v0, v1, n))
            stop |= metrics.rectangles_overlap(metrics.body_rectangle(Xk, p),
                                               metrics.body_rectangle(Xo, p))
        if stop.any():
            i = int(np.argmax(stop)) + 1
            X.append(Xk[:i])
            if commands_other is not None:
                X_o.append(Xo[:i])
            break
        X.append(Xk)
        if commands_other is not None:
            X_o.append(Xo)
    X = np.concatenate(X)
    X_o = np.concatenate(X_o) if commands_other is not None else None
    t = plant.DT_PLANT_S * np.arange(len(X))
    road = scenario.road
    return metrics.state_metrics(
        t, X, e_ref_m=scenario.e_ref_m, lane_half_width_m=scenario.lane_half_width_m,
        abort_lat_err_m=scenario.abort_lat_err_m, left_edge_m=road.left_edge_m,
        right_edge_m=road.right_edge_m, params=p, X_other=X_o,
    )


def _assert_metrics_close(a, b, rtol=1e-9):
    for key in STATE_KEYS:
        if np.isnan(b[key]):
            assert np.isnan(a[key]), key
        else:
            assert a[key] == pytest.approx(b[key], rel=rtol, abs=1e-12), key
    for key in FLAGS:
        assert a[key] == b[key], key


@pytest.fixture(scope="module")
def s2_host():
    scenario = make_scenario("s2", 25.0)
    ctrl = HostESC(scenario.vehicle)
    return scenario, ctrl, closed_loop.run(scenario, ctrl)


def test_device_metrics_equal_the_numpy_reference_on_s2(s2_host):
    scenario, ctrl, out = s2_host
    assert out.status == "ok" and out.metrics["max_abs_lat_err_m"] > 0.8  # the ice did act
    _assert_metrics_close(out.metrics, _resimulate(scenario, ctrl.commands))


def test_device_metrics_equal_the_numpy_reference_on_s3_with_a_collision(monkeypatch):
    recorded = []

    class RecordingDriver(other_vehicle.HumanDriver):
        def step(self, state, t, x, mu, u_applied):
            cmd, state, info = super().step(state, t, x, mu, u_applied)
            recorded.append((np.array(cmd.u_start), np.array(cmd.u_end)))
            return cmd, state, info

    monkeypatch.setattr(other_vehicle, "HumanDriver", RecordingDriver)
    scenario = make_scenario("s3", 25.0)
    ctrl = HostESC(scenario.vehicle)
    out = closed_loop.run(scenario, ctrl)
    assert out.status == "ok" and out.metrics["collided"] and "collision" in out.message
    ref = _resimulate(scenario, ctrl.commands, recorded)
    _assert_metrics_close(out.metrics, ref)
    assert out.metrics["min_clearance_m"] == 0.0
    # the trace's clearance column is the numpy geometry at the trace rows
    assert out.trace.clearance_m.min() >= 0.0 and out.trace.clearance_m.iloc[-1] == 0.0


def test_device_esc_run_equals_the_host_path_to_round_off(s2_host):
    scenario, _, host = s2_host
    device = closed_loop.run(scenario, "esc")
    assert device.status == host.status == "ok" and device.message == host.message
    _assert_metrics_close(device.metrics, host.metrics)
    for key in ("esc_intervention_time_s", "esc_first_intervention_s_m"):
        assert device.metrics[key] == pytest.approx(host.metrics[key], rel=1e-12)
    assert list(device.trace.columns) == list(host.trace.columns)
    assert len(device.trace) == len(host.trace)
    np.testing.assert_allclose(device.trace.to_numpy(), host.trace.to_numpy(), rtol=1e-9, atol=1e-8)


@pytest.mark.parametrize("gains", [
    ESCGains(), ESCGains(yaw_exit_threshold_radps=0.04), ESCGains(brush_feedforward=False),
    ESCGains(sideslip_feedforward=False, engine_restore_Nm_per_s=float("inf")),
])
def test_esc_step_in_jax_equals_the_python_step(gains):
    scenario = make_scenario("s2", 25.0)
    ctrl = ESCController(LC500, gains)
    policy, data = ctrl.device_policy(scenario)
    rng = np.random.default_rng(7)
    x0 = closed_loop.initial_state(scenario)
    step = jax.jit(policy.step)
    py_state = ctrl.init(scenario)
    jx_state = policy.init(data)
    for k in range(300):
        x = x0.copy()
        x[dt.IS] = rng.uniform(0.0, 800.0)
        x[dt.IE] = -1.85 + rng.normal(0.0, 1.0)
        x[dt.ITHETA] = rng.normal(0.0, 0.1)
        x[dt.IVX] = rng.uniform(5.0, 35.0)
        x[dt.IR] = rng.normal(0.0, 0.4)  # the ESC acts on many of these
        u = np.concatenate([[rng.normal(0.0, 0.1), rng.uniform(0.0, 2000.0)],
                            -rng.uniform(0.0, 500.0, 4)])
        cmd, py_state, info = ctrl.step(py_state, Measurement(0.02 * k, np.zeros(9), x, u))
        u0, u1, jx_state, jinfo = step(data, jx_state, jnp.asarray(x), jnp.asarray(u))
        np.testing.assert_allclose(np.asarray(u0), cmd.u_start, rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(np.asarray(u1), cmd.u_end, rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(np.asarray(jinfo), [info[key] for key in policy.info_keys],
                                   rtol=1e-12, atol=1e-9)
        assert bool(jx_state.active) == py_state.active
    assert float(jx_state.intervention_time_s) == pytest.approx(py_state.intervention_time_s)
    assert py_state.intervention_time_s > 1.0  # the ESC branch was exercised


def _ice(v, length, distance_m=200.0):
    patches = (IcePatch("front", 40.0, length), IcePatch("rear", 90.0, length + 2.0))
    return make_scenario("s2", v, patches=patches, distance_m=distance_m)


def _bits(out):
    m = {k: v for k, v in out.metrics.items() if k != "wall_time_s"}
    return repr(m), out.trace.to_numpy().tobytes()


def test_batched_runs_do_not_depend_on_their_batch_and_agree_with_single_runs():
    a, b, c, d = _ice(25.0, 12.0), _ice(15.0, 5.0), _ice(20.0, 9.0), _ice(25.0, 6.0)
    first = closed_loop.run_batch([a, b, c], "esc")
    second = closed_loop.run_batch([d, c, a, b, a], "esc")
    assert _bits(first[0]) == _bits(second[2]) == _bits(second[4])
    assert _bits(first[1]) == _bits(second[3]) and _bits(first[2]) == _bits(second[1])
    for out, scenario in zip(first, (a, b, c)):
        single = closed_loop.run(scenario, "esc")
        assert out.status == single.status and out.message == single.message
        _assert_metrics_close(out.metrics, single.metrics)
        np.testing.assert_allclose(out.trace.to_numpy(), single.trace.to_numpy(), rtol=1e-9,
                                   atol=1e-8)
    # a controller without a device step runs one by one, as run() does
    host = closed_loop.run_batch([a], HostESC(a.vehicle))[0]
    _assert_metrics_close(host.metrics, first[0].metrics)


def test_device_run_ends_by_time_limit_and_by_divergence_as_the_host_path():
    timed = _ice(20.0, 9.0).replace(max_time_s=3.0)
    dev, host = closed_loop.run(timed, "esc"), closed_loop.run(timed, HostESC(LC500))
    assert dev.message == host.message and "time limit" in dev.message
    assert dev.metrics["sim_time_s"] == host.metrics["sim_time_s"] == pytest.approx(3.0)
    # negative drag, planted past the validation (as in test_closed_loop): a numerical blow-up
    blow_up = _ice(25.0, 9.0, distance_m=700.0).replace(abort_lat_err_m=1e4)
    object.__setattr__(blow_up, "vehicle", dataclasses.replace(LC500, drag_quad=-20.0))
    dev = closed_loop.run(blow_up, make_esc(blow_up))
    host = closed_loop.run(blow_up, HostESC(blow_up.vehicle))
    assert dev.status == host.status == "diverged" and dev.message == host.message
    _assert_metrics_close(dev.metrics, host.metrics)


def test_repeated_mpc_runs_are_bit_identical():
    scenario = _ice(25.0, 9.0, distance_m=100.0)
    runs = [closed_loop.run(scenario, "mpc") for _ in range(2)]
    timing = [k for k in runs[0].metrics if "_ms" in k or k == "wall_time_s"]
    m0, m1 = ({k: v for k, v in r.metrics.items() if k not in timing} for r in runs)
    assert repr(m0) == repr(m1)
    cols = [c for c in runs[0].trace.columns if c != "mpc_solve_ms"]
    assert runs[0].trace[cols].equals(runs[1].trace[cols])


def test_small_packing_round_trips_in_vectors_of_at_most_64_doubles():
    """The per-period program gets its data in vectors XLA:CPU counts as small (at most 512
    bytes each, so it runs the program on the calling thread): every vector is within that,
    no leaf is split, and unpacking gives every leaf back exactly, S3's two cars included."""
    for scenario in (make_scenario("s2", 25.0), make_scenario("s3")):
        tree = (scenario.vehicle, start.car_envs(scenario), start.run_limits(scenario))
        flats, layout = _pytree.pack_small(tree)
        assert len(flats) >= 2 and all(f.size <= _pytree.SMALL_DOUBLES for f in flats)
        assert sum(f.size for f in flats) == _pytree.pack(tree)[0].size
        back = _pytree.unpack_small(flats, layout)
        for a, b in zip(jax.tree_util.tree_leaves(tree), jax.tree_util.tree_leaves(back)):
            assert np.array_equal(np.asarray(a, dtype=float), b)


_THREADS = """
import os, sys
{setup}
tids = os.listdir("/proc/self/task")
names = [open(f"/proc/self/task/{{t}}/comm").read().strip() for t in tids]
masks = {{tuple(sorted(os.sched_getaffinity(int(t)))) for t in tids}}
print(names.count("tf_XLAEigen"), sorted(masks))
"""


@pytest.mark.skipif(not hasattr(os, "sched_getaffinity") or len(os.sched_getaffinity(0)) < 2,
                    reason="needs Linux and two cores")
def test_drifteval_s_first_use_of_jax_gives_xla_one_pool_thread_and_every_thread_all_cores():
    """XLA sizes its pool by the cores the process may use when its CPU client starts (two
    pool threads here with plain JAX); drifteval starts it with one where it first uses JAX
    (importing drifteval starts none), and leaves every thread free to run on every core the
    process may use."""
    cores = sorted(os.sched_getaffinity(0))

    def threads(setup: str) -> str:
        out = subprocess.run([sys.executable, "-c", _THREADS.format(setup=setup)],
                             capture_output=True, text=True, check=True)
        return out.stdout.strip()

    plain = threads("import jax; jax.config.update('jax_platforms', 'cpu'); jax.devices()")
    assert plain == f"{len(cores)} [{tuple(cores)}]"  # XLA's own sizing: a thread per core
    assert threads("import drifteval") == f"0 [{tuple(cores)}]"  # no JAX, no XLA client
    assert threads("import drifteval.sim.plant") == f"1 [{tuple(cores)}]"


@pytest.mark.skipif(not hasattr(os, "sched_getaffinity") or len(os.sched_getaffinity(0)) < 2,
                    reason="needs Linux and two cores")
def test_bench_mpc_measures_with_every_thread_on_one_core_as_a_worker(monkeypatch):
    """``bench mpc`` pins XLA's pool thread with the caller (as a campaign worker is pinned),
    not the calling thread alone, and gives every thread its affinity back afterwards."""
    from drifteval._jax import thread_ids
    from drifteval.bench import mpc as bench_mpc

    cores = os.sched_getaffinity(0)
    seen = []

    def fake_closed_loop(scenario, **settings):
        seen.append(_masks(thread_ids()))
        return {"solve_ms": {}}

    before = _masks(thread_ids())
    monkeypatch.setattr(bench_mpc, "_closed_loop", fake_closed_loop)
    bench_mpc.run_mpc_bench(tight=False, compile_times=False, s1=False)
    (during,) = seen
    assert len(during) > 1  # the XLA pool thread is there to be pinned
    assert all(mask == {min(cores)} for mask in during.values())
    after = _masks(before)
    assert after == {tid: before[tid] for tid in after}


def _masks(tids):
    """The affinity of each of ``tids`` still alive."""
    out = {}
    for tid in tids:
        try:
            out[tid] = frozenset(os.sched_getaffinity(tid))
        except OSError:  # exited meanwhile
            pass
    return out


class _AffinitySpy(HostESC):
    """The host ESC, recording the masks of the calling thread and of XLA's threads."""

    def step(self, state, meas):
        from drifteval import _jax

        self.seen.append(_masks([threading.get_native_id(), *_jax._XLA_THREADS]))
        if len(self.seen) == 1:  # a thread started inside the run inherits the pin
            self.late = threading.Thread(target=self.release.wait, daemon=True)
            self.late.start()
        return super().step(state, meas)


def _spy():
    spy = _AffinitySpy(LC500)
    spy.seen, spy.release = [], threading.Event()
    return spy


def _one_core_each(seen):
    return all(len(set(s.values())) == 1 and len(next(iter(s.values()))) == 1 for s in seen)


needs_two_cores = pytest.mark.skipif(
    not hasattr(os, "sched_getaffinity") or len(os.sched_getaffinity(0)) < 2,
    reason="needs Linux and two cores")


@pytest.fixture
def no_live_scopes(monkeypatch):
    """No other scope open (an earlier test's hung run may hold one: its thread never leaves
    it), and XLA's threads free on every core, as in a fresh process."""
    from drifteval import _jax

    monkeypatch.setattr(_jax, "_SCOPES", {})
    monkeypatch.setattr(_jax, "_XLA_SAVED", {})
    cores = os.sched_getaffinity(0)
    for tid in _masks(_jax._XLA_THREADS):
        os.sched_setaffinity(tid, cores)


@needs_two_cores
def test_a_run_keeps_xla_threads_on_the_callers_core_and_gives_the_masks_back(monkeypatch,
                                                                            no_live_scopes):
    from drifteval import _jax

    assert _jax._XLA_THREADS  # the threads the scope moves
    cores = frozenset(os.sched_getaffinity(0))
    scenario = _ice(25.0, 9.0, distance_m=30.0)
    spy = _spy()
    closed_loop.run(scenario, spy)
    assert spy.seen and _one_core_each(spy.seen)
    assert set(_masks(spy.seen[0]).values()) == {cores}
    assert os.sched_getaffinity(spy.late.native_id) == cores  # the late thread's pin undone
    spy.release.set()
    # the calling thread alone on one core: XLA's threads join it, and go back afterwards
    one = max(cores)
    os.sched_setaffinity(0, {one})
    try:
        spy = _spy()
        closed_loop.run_batch([scenario], spy)
        assert all(set(s.values()) == {frozenset({one})} for s in spy.seen)
        assert set(_masks(_jax._XLA_THREADS).values()) == {cores}
        assert os.sched_getaffinity(0) == {one}
    finally:
        os.sched_setaffinity(0, cores)
        spy.release.set()
    # a process (here: every thread) already on one core: nothing moves
    calls = []
    with _jax.pinned_to_one_core(one):
        real = os.sched_setaffinity
        monkeypatch.setattr(os, "sched_setaffinity", lambda *a: (calls.append(a), real(*a)))
        spy = _spy()
        closed_loop.run(scenario, spy)
        monkeypatch.setattr(os, "sched_setaffinity", real)
        spy.release.set()
    assert spy.seen and calls == []


@needs_two_cores
def test_two_runs_in_two_threads_get_a_core_each_and_a_hung_one_keeps_only_its_own(
        no_live_scopes):
    from drifteval import _jax

    cores = frozenset(os.sched_getaffinity(0))
    first_in, second_done, release = threading.Event(), threading.Event(), threading.Event()
    seen, errors = {}, []
    late = threading.Thread(target=release.wait, daemon=True)

    def first():  # a scope that stays open, as one in a hung run would
        with _jax.xla_on_callers_core():
            seen["first"] = _masks([threading.get_native_id(), *_jax._XLA_THREADS])
            late.start()  # started inside a scope: it inherits this thread's pin
            first_in.set()
            assert second_done.wait(20)
        seen["first out"] = _masks([threading.get_native_id()])

    def second():
        assert first_in.wait(20)
        spy = _spy()
        closed_loop.run(_ice(25.0, 9.0, distance_m=30.0), spy)
        spy.release.set()
        seen["second"] = spy.seen
        seen["after second"] = _masks(_jax._XLA_THREADS)
        second_done.set()

    def guarded(fn):
        try:
            fn()
        except BaseException as exc:  # noqa: BLE001 - reported by the test below
            errors.append(exc)

    threads = [threading.Thread(target=guarded, args=(f,), daemon=True) for f in (first, second)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert not errors and not any(t.is_alive() for t in threads), errors
    (core_a,) = set(seen["first"].values())
    assert len(core_a) == 1
    # the second run got the other core, and XLA's threads came with it
    assert _one_core_each(seen["second"])
    (core_b,) = set(seen["second"][0].values())
    assert core_b != core_a
    assert set(seen["after second"].values()) == {core_a}  # back with the scope still open
    assert set(seen["first out"].values()) == {cores}
    assert set(_masks(_jax._XLA_THREADS).values()) == {cores}
    assert os.sched_getaffinity(late.native_id) == cores
    assert not _jax._SCOPES and not _jax._XLA_SAVED
    release.set()


@needs_two_cores
def test_drifteval_pin_xla_0_leaves_every_thread_where_it_is(monkeypatch, no_live_scopes):
    """``DRIFTEVAL_PIN_XLA=0`` turns the closed loop's pinning off (docs/design.md, "XLA's
    threads on a small machine")."""
    monkeypatch.setenv("DRIFTEVAL_PIN_XLA", "0")
    calls = []
    real = os.sched_setaffinity
    monkeypatch.setattr(os, "sched_setaffinity", lambda *a: (calls.append(a), real(*a)))
    spy = _spy()
    closed_loop.run(_ice(25.0, 9.0, distance_m=30.0), spy)
    spy.release.set()
    assert spy.seen and calls == []
    assert set(spy.seen[0].values()) == {frozenset(os.sched_getaffinity(0))}
