"""A [search] with method = "cmaes" (optuna's CmaEsSampler, from the ``cmaes`` package): its
points come from CMA-ES and not from the fallback sampler, and a stopped search resumes to the
same rows, as tests/test_adaptive.py checks for TPE."""

from __future__ import annotations

import logging
from pathlib import Path

import pandas as pd
import pytest

from tests.helpers import ADAPTIVE_BASE, reproducible_rows, run_cli

# two random parameters: the patch's length and its friction
SEARCH = ADAPTIVE_BASE.replace("length_m = {{ uniform = [5, 40] }} }}",
                      "length_m = {{ uniform = [5, 40] }}, mu = {{ uniform = [0.05, 0.3] }} }}"
                      ) + """
[search]
method = "{method}"
runs = 8
batch = 4
"""
POINT = ["patch0_length_m", "patch0_mu"]


def spec(tmp_path: Path, name: str, method: str) -> Path:
    tmp_path.mkdir(exist_ok=True)
    path = tmp_path / f"{name}.toml"
    path.write_text(SEARCH.format(name=name, method=method))
    return path


class _Records(logging.Handler):
    def __init__(self):
        super().__init__(logging.WARNING)
        self.messages: list[str] = []

    def emit(self, record):
        self.messages.append(record.getMessage())


@pytest.fixture
def optuna_warnings():
    """The messages optuna logs at WARNING or above while the test runs, CmaEsSampler's fallback
    to its independent sampler among them (optuna's logger does not propagate to the root)."""
    handler = _Records()
    logger = logging.getLogger("optuna")
    logger.addHandler(handler)
    yield handler.messages
    logger.removeHandler(handler)


def test_a_cmaes_search_samples_with_cmaes_and_resumes_to_the_same_rows(tmp_path,
                                                                        optuna_warnings):
    result = run_cli("run", spec(tmp_path, "cma", "cmaes"), "--results", tmp_path / "r",
                     "--jobs", 1)
    assert result.exit_code == 0, result.output
    assert optuna_warnings == []
    frame = reproducible_rows(tmp_path / "r" / "cma")
    assert len(frame) == 8 and sorted(frame.ice_set) == list(range(8))

    # the same search with optuna's RandomSampler: CmaEsSampler draws its first round (no
    # told trial yet) with a RandomSampler of the same seed, and the later rounds from CMA-ES
    result = run_cli("run", spec(tmp_path, "rnd", "random"), "--results", tmp_path / "r",
                     "--jobs", 1)
    assert result.exit_code == 0, result.output
    cma = frame.sort_values("ice_set")[POINT].to_numpy()
    rnd = reproducible_rows(tmp_path / "r" / "rnd").sort_values("ice_set")[POINT].to_numpy()
    assert (cma[:4] == rnd[:4]).all()
    assert (cma[4:] != rnd[4:]).all()

    stopped = run_cli("run", spec(tmp_path / "again", "cma", "cmaes"), "--results",
                      tmp_path / "again" / "r", "--jobs", 1, "--max-runs", 6)
    assert stopped.exit_code == 0, stopped.output
    assert len(reproducible_rows(tmp_path / "again" / "r" / "cma")) == 6
    resumed = run_cli("resume", tmp_path / "again" / "r" / "cma", "--jobs", 1)
    assert resumed.exit_code == 0, resumed.output
    pd.testing.assert_frame_equal(reproducible_rows(tmp_path / "again" / "r" / "cma"), frame)
