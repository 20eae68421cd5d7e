import drifteval  # noqa: F401  (configures float64 and the compilation cache before any test)

import pytest


@pytest.fixture
def count_runs(monkeypatch):
    """The run ids that in-process (--jobs 1) pools hand to run_task, in order."""
    import drifteval.campaign.pool as pool

    calls = []
    original = pool.run_task

    def counting(specs, worker=False):
        calls.extend(spec.run_id for spec in specs)
        return original(specs, worker=worker)

    monkeypatch.setattr(pool, "run_task", counting)
    return calls
