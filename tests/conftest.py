import drifteval  # noqa: F401  (configures float64 and the compilation cache before any test)

import pytest


@pytest.fixture
def count_runs(monkeypatch):
    """The run ids that in-process (--jobs 1) pools hand to run_one, in order."""
    import drifteval.campaign.pool as pool

    calls = []
    original = pool.run_one

    def counting(spec, worker=False):
        calls.append(spec.run_id)
        return original(spec, worker=worker)

    monkeypatch.setattr(pool, "run_one", counting)
    return calls
