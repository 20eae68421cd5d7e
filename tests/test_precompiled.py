"""The store of compiled programs (drifteval._precompiled): keys that determine the program
exactly, files that cannot poison a run, and closed loops whose bits do not depend on whether a
program was traced, compiled afresh or loaded from disk."""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np
import pytest

from drifteval import _precompiled as pc
from drifteval.control.esc_jax import ESCPolicy
from drifteval.scenario.loop import LoopConfig
from drifteval.scenario.scenarios import make_scenario
from drifteval.sim import closed_loop, device_loop, period


@pytest.fixture
def store(tmp_path, monkeypatch):
    """A store of its own (beside a compilation cache of its own)."""
    monkeypatch.setenv("DRIFTEVAL_JAX_CACHE", str(tmp_path / "jax"))
    monkeypatch.setenv(pc.ENV, "1")
    return pc.store_root()


class _Named(NamedTuple):
    a: int
    b: float


@dataclasses.dataclass(frozen=True)
class _UserPolicy:  # defined outside the package: its code is not in the code key
    gain: float = 1.0


def test_static_values_are_encoded_exactly_or_refused():
    assert pc._exact(0.1) != pc._exact(float(np.nextafter(0.1, 1.0)))  # one ulp apart: two keys
    assert pc._exact(1) != pc._exact(1.0) != pc._exact(True)
    assert pc._exact((1, "a")) != pc._exact([1, "a"])
    assert pc._exact(ESCPolicy()) == pc._exact(ESCPolicy())
    assert pc._exact(ESCPolicy()) != pc._exact(ESCPolicy(brush_feedforward=False))
    with pytest.raises(pc._NotExact):  # a named tuple of a test module: not the package's code
        pc._exact(_Named(1, 2.0))
    with pytest.raises(pc._NotExact):
        pc._exact(_UserPolicy())
    with pytest.raises(pc._NotExact):
        pc._exact(object())


def _toy(x, y, n: int):
    return jnp.sin(jnp.concatenate([-x, y])) * n + jnp.cumsum(x).sum()


def test_a_program_is_stored_then_loaded_with_the_same_bits(store):
    x, y = np.linspace(0.0, 1.0, 5), np.linspace(-1.0, 2.0, 3)
    want = np.asarray(__import__("jax").jit(_toy, static_argnames=("n",))(x, y, n=3))
    first = pc.precompiled(_toy, static_argnames=("n",), name="tests.toy")
    got = np.asarray(first(x, y, n=3))
    assert (first.stored, first.loaded) == (1, 0)
    again = pc.precompiled(_toy, static_argnames=("n",), name="tests.toy")  # a new process's
    assert np.array_equal(np.asarray(again(x, y, 3)), got)  # the static by position: same key
    assert (again.stored, again.loaded) == (0, 1)
    assert np.array_equal(got, want)
    other = pc.precompiled(_toy, static_argnames=("n",), name="tests.toy")
    other(x, y, n=4)  # another static value: another program
    other(x[:4], y, n=3)  # another shape: another program
    assert (other.stored, other.loaded) == (2, 0)
    assert len(list(store.rglob("*.bin"))) == 3, sorted(map(str, store.rglob("*")))


def test_a_damaged_file_is_a_miss_and_is_written_again(store):
    x, y = np.ones(4), np.ones(2)
    fn = pc.precompiled(_toy, static_argnames=("n",), name="tests.toy-damaged")
    want = np.asarray(fn(x, y, n=2))
    (path,) = store.rglob("*.bin")
    path.write_bytes(path.read_bytes()[:-100])  # cut short
    fresh = pc.precompiled(_toy, static_argnames=("n",), name="tests.toy-damaged")
    assert np.array_equal(np.asarray(fresh(x, y, n=2)), want)
    assert (fresh.stored, fresh.loaded) == (1, 0)
    assert pc._read(path) is not None  # rewritten whole


def test_verify_refuses_a_stored_program_that_is_not_the_trace(store, monkeypatch):
    x, y = np.ones(4), np.ones(2)
    pc.precompiled(_toy, static_argnames=("n",), name="tests.toy-verify")(x, y, n=2)
    (path,) = store.rglob("*.bin")
    blob = path.read_bytes()
    head = len(pc._MAGIC)
    path.write_bytes(blob[: head + 64] + b"0" * 64 + blob[head + 128 :])  # another fingerprint
    monkeypatch.setenv(pc.ENV, "verify")
    fn = pc.precompiled(_toy, static_argnames=("n",), name="tests.toy-verify")
    with pytest.raises(RuntimeError, match="not the program its trace gives now"):
        fn(x, y, n=2)


def test_a_user_static_is_traced_never_stored(store):
    def f(x, policy):
        return x * policy.gain

    fn = pc.precompiled(f, static_argnames=("policy",), name="tests.user-static")
    assert float(fn(np.asarray(2.0), policy=_UserPolicy(3.0))) == 6.0
    assert fn.stored == 0 and not list(store.rglob("*.bin"))


def _timing(name: str) -> bool:
    return "wall" in name or name.endswith("_ms") or "_ms_" in name


def _outcome_bits(outcome) -> tuple:
    metrics = sorted((k, v) for k, v in outcome.metrics.items() if not _timing(k))
    trace = outcome.trace[[c for c in outcome.trace.columns if not _timing(c)]]
    return outcome.status, repr(metrics), trace.to_numpy().tobytes()


@pytest.mark.slow
def test_closed_loops_have_the_same_bits_traced_compiled_and_loaded(store, monkeypatch):
    """An MPC run, an MPC run with a latency (the real loop's period and prediction) and an ESC
    run (the device loop): traced by jax.jit (the store off), compiled afresh and stored, and
    loaded from the store with every load checked against a fresh trace (verify)."""
    cases = [
        (make_scenario("s2", 25.0, distance_m=300.0), "mpc"),
        (make_scenario("s2", 25.0, distance_m=300.0, loop=LoopConfig(latency_s=0.02)), "mpc"),
        (make_scenario("s2", 25.0, distance_m=300.0), "esc"),
    ]
    programs = [period._period, period._start, period._period_loop, period._start_loop,
                device_loop._device_run]
    results = {}
    for mode in ("1", "verify", "0"):  # the plain jit last: its programs are not stored
        monkeypatch.setenv(pc.ENV, mode)
        for p in programs:
            p._memo.clear()  # as a new process meets them
        results[mode] = [_outcome_bits(closed_loop.run(sc, ctrl)) for sc, ctrl in cases]
    assert results["0"] == results["1"] == results["verify"]
    assert len(list(store.rglob("*.bin"))) >= 5
    assert period._period.loaded >= 1 and device_loop._device_run.loaded >= 1
