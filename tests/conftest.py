import pytest

from drifteval._jax import configure_jax

configure_jax()  # float64 and the compilation cache before any test computes with JAX


@pytest.fixture
def count_runs(monkeypatch):
    """The run ids that in-process (--jobs 1) pools hand to run_task, in order."""
    import drifteval.campaign.pool.inline as inline  # the --jobs 1 runner, which calls run_task

    calls = []
    original = inline.run_task

    def counting(specs, worker=False):
        calls.extend(spec.run_id for spec in specs)
        return original(specs, worker=worker)

    monkeypatch.setattr(inline, "run_task", counting)
    return calls
