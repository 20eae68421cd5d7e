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


def _key_of(path) -> str:
    return pc._header(path.read_bytes())["key"]


def _rewrite(path, payload: bytes | None = None, out_tree: bytes | None = None, **header):
    """Write ``path`` again in the store's format, its header's fields or parts changed (with
    checksums that hold, as the store's own writer would compute them)."""
    blob = path.read_bytes()
    old = pc._header(blob)
    at = old.pop("_end")
    parts = {}
    for name in pc._PARTS:
        parts[name] = blob[at : at + old[name][0]]
        at += old[name][0]
    parts.update({k: v for k, v in (("payload", payload), ("out_tree", out_tree)) if v})
    old.update(header)
    old.update({n: [len(b), __import__("hashlib").sha256(b).hexdigest()] for n, b in parts.items()})
    text = __import__("json").dumps(old).encode()
    path.write_bytes(pc._MAGIC + len(text).to_bytes(pc._HEADER_LEN, "big") + text
                     + b"".join(parts.values()))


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
    assert pc._read(path, _key_of(path)) is not None  # rewritten whole


def test_verify_refuses_a_stored_program_that_is_not_the_trace(store, monkeypatch):
    x, y = np.ones(4), np.ones(2)
    pc.precompiled(_toy, static_argnames=("n",), name="tests.toy-verify")(x, y, n=2)
    (path,) = store.rglob("*.bin")
    _rewrite(path, fingerprint="0" * 64)  # another program's fingerprint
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
    # 180 m: through the front patch (147 m) and a little after it
    cases = [
        (make_scenario("s2", 25.0, distance_m=180.0), "mpc"),
        (make_scenario("s2", 25.0, distance_m=180.0, loop=LoopConfig(latency_s=0.02)), "mpc"),
        (make_scenario("s2", 25.0, distance_m=180.0), "esc"),
    ]
    programs = [period.advance_period, period.start_period, period.advance_period_loop,
                period.start_period_loop, device_loop._device_run]
    results = {}
    for mode in ("1", "verify", "0"):  # the plain jit last: its programs are not stored
        monkeypatch.setenv(pc.ENV, mode)
        for p in programs:
            p._memo.clear()  # as a new process meets them
        results[mode] = [_outcome_bits(closed_loop.run(sc, ctrl)) for sc, ctrl in cases]
    assert results["0"] == results["1"] == results["verify"]
    assert len(list(store.rglob("*.bin"))) >= 5
    assert period.advance_period.loaded >= 1 and device_loop._device_run.loaded >= 1


def _toy_files(store, *calls) -> list:
    """The file each call of the toy program is stored in, in call order."""
    files = []
    for args, n in calls:
        before = set(store.rglob("*.bin"))
        pc.precompiled(_toy, static_argnames=("n",), name="tests.toy-swap")(*args, n=n)
        (new,) = set(store.rglob("*.bin")) - before
        files.append(new)
    return files


@pytest.mark.parametrize("other", ["static", "shape"])
def test_a_file_under_another_signatures_name_is_never_loaded(store, other):
    """A file copied over another signature's (another static value, other shapes) is a miss:
    the call gives the traced program's bits, and the file is written again with its own key."""
    x, y = np.linspace(0.0, 1.0, 4), np.ones(2)
    theirs = ((x, y), 3) if other == "static" else ((np.ones(7), y), 2)
    mine, swapped = _toy_files(store, ((x, y), 2), theirs)
    key = _key_of(mine)
    mine.write_bytes(swapped.read_bytes())
    fn = pc.precompiled(_toy, static_argnames=("n",), name="tests.toy-swap")
    want = np.asarray(__import__("jax").jit(_toy, static_argnames=("n",))(x, y, n=2))
    assert np.array_equal(np.asarray(fn(x, y, n=2)), want)
    assert (fn.loaded, fn.stored) == (0, 1)
    assert _key_of(mine) == key


def test_a_loaded_program_whose_first_call_fails_is_traced_and_removed(store):
    """A file whose key is the asked one but whose executable is another's (of other shapes:
    its first call raises a TypeError) falls back to the trace, and the file goes."""
    x, y = np.ones(4), np.ones(2)
    mine, theirs = _toy_files(store, ((x, y), 2), ((np.ones(6), y), 2))
    key = _key_of(mine)
    mine.write_bytes(theirs.read_bytes())
    _rewrite(mine, key=key)
    fn = pc.precompiled(_toy, static_argnames=("n",), name="tests.toy-swap")
    want = np.asarray(__import__("jax").jit(_toy, static_argnames=("n",))(x, y, n=2))
    assert np.array_equal(np.asarray(fn(x, y, n=2)), want)
    assert fn.loaded == 1 and not mine.exists()
    assert np.array_equal(np.asarray(fn(x, y, n=2)), want)  # the jit from now on


class _Marker:
    """A pickle that creates a file when it is loaded."""

    def __init__(self, path):
        self.path = str(path)

    def __reduce__(self):
        return (open, (self.path, "w"))


@pytest.mark.parametrize("part", ["payload", "out_tree"])
def test_a_crafted_payload_is_never_executed(store, tmp_path, part):
    x, y = np.ones(4), np.ones(2)
    (path,) = _toy_files(store, ((x, y), 2))
    marker = tmp_path / "marker"
    _rewrite(path, **{part: __import__("pickle").dumps(_Marker(marker))})
    fn = pc.precompiled(_toy, static_argnames=("n",), name="tests.toy-swap")
    want = np.asarray(__import__("jax").jit(_toy, static_argnames=("n",))(x, y, n=2))
    assert np.array_equal(np.asarray(fn(x, y, n=2)), want)
    assert not marker.exists()
    assert (fn.loaded, fn.stored) == (0, 1)  # refused, removed and written again


@pytest.mark.parametrize("what", ["folder", "file"])
def test_a_store_others_can_write_is_not_used(store, capfd, what):
    """A store folder or file writable by group or others is refused with one line on stderr,
    and the program is traced (the same bits). A refused folder is not written to; a refused
    file is replaced by one of the user's own."""
    x, y = np.ones(4), np.ones(2)
    want = np.asarray(__import__("jax").jit(_toy, static_argnames=("n",))(x, y, n=2))
    (path,) = _toy_files(store, ((x, y), 2))
    (path.parent if what == "folder" else path).chmod(0o777 if what == "folder" else 0o666)
    pc.clear()
    capfd.readouterr()
    fn = pc.precompiled(_toy, static_argnames=("n",), name="tests.toy-swap")
    assert np.array_equal(np.asarray(fn(x, y, n=2)), want)
    assert fn.loaded == 0
    if what == "folder":  # other programs of the process: no file, no second line
        other = pc.precompiled(_toy, static_argnames=("n",), name="tests.toy-swap")
        other(x, y, n=5)
        assert fn.stored == other.stored == 0 and len(list(store.rglob("*.bin"))) == 1
    else:
        assert fn.stored == 1 and path.stat().st_mode & 0o777 == 0o600
    err = capfd.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "writable by group or others" in err[0], err
    assert str(path if what == "file" else path.parent) in err[0]


def test_the_store_is_private_to_its_user(store):
    x, y = np.ones(4), np.ones(2)
    (path,) = _toy_files(store, ((x, y), 2))
    assert path.stat().st_mode & 0o777 == 0o600
    assert path.parent.stat().st_mode & 0o077 == 0


@pytest.mark.parametrize("value", ["disable", "2", "verfy"])
def test_an_unknown_mode_is_refused(monkeypatch, value):
    monkeypatch.setenv(pc.ENV, value)
    with pytest.raises(pc.ModeError, match=f"{pc.ENV} must be one of .*got '{value}'"):
        pc.mode()


def test_an_unknown_mode_is_bad_input_of_every_command(tmp_path):
    import os
    import subprocess
    import sys

    env = dict(os.environ, **{pc.ENV: "disable"})
    done = subprocess.run([sys.executable, "-m", "drifteval.cli", "status", str(tmp_path)],
                          env=env, capture_output=True, text=True)
    assert done.returncode == 2
    assert done.stderr.strip().splitlines() == [
        f"Error: {pc.ENV} must be one of 1, on, true, yes, 0, off, false, no, verify, "
        "got 'disable'"]


@pytest.mark.parametrize("home", ["", "relative/home"])
def test_the_cache_is_in_the_users_home_whatever_home_says(monkeypatch, home):
    import pwd

    from drifteval._jax import cache_dir

    monkeypatch.delenv("DRIFTEVAL_JAX_CACHE", raising=False)
    monkeypatch.setenv("HOME", home)
    want = pwd.getpwuid(__import__("os").getuid()).pw_dir
    assert cache_dir() == __import__("pathlib").Path(want, ".cache", "drifteval", "jax")


@pytest.mark.slow
def test_a_swapped_closed_loop_program_gives_the_rows_of_the_store_off(store, monkeypatch):
    """The device loop's executable of a ``trace_every=1`` run copied over the default run's:
    the default run keeps its own trace and metrics (as with the store off) and the file is
    written again with its own key."""
    sc = make_scenario("s2", 25.0, distance_m=200.0)
    programs = [device_loop._device_run]

    def fresh_run(**kw):
        for p in programs:
            p._memo.clear()  # as a new process meets them
        return closed_loop.run(sc, "esc", **kw)

    fresh_run(trace_every=1)
    every = {p for p in store.rglob("*.bin") if "_device_run" in _key_of(p)}
    fresh_run()
    (mine,) = {p for p in store.rglob("*.bin") if "_device_run" in _key_of(p)} - every
    key = _key_of(mine)
    mine.write_bytes(next(iter(every)).read_bytes())
    swapped = fresh_run()
    monkeypatch.setenv(pc.ENV, "0")
    off = fresh_run()
    assert _outcome_bits(swapped) == _outcome_bits(off)
    assert len(off.trace) < 0.5 * len(fresh_run(trace_every=1).trace)
    assert _key_of(mine) == key
