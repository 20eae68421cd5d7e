"""The campaign layer's layout: the spec a package of modules of one subject each, the Dask
executor in the pool, numpy's seeding in a module of its own; the user's choice of where runs go
is the executor (``--executor``, ``launch(executor=)``), "backend" the pool's protocol alone;
the former names keep working for one release with a deprecation; no helper or alias nobody
calls, no underscore name imported between the layer's modules."""

import ast
import importlib
import warnings
from pathlib import Path

import numpy as np
import pytest

from drifteval._deprecation import deprecation_message
from drifteval.campaign.errors import LaunchArgumentError
from drifteval.campaign.launch import check_launch_arguments, launch
from drifteval.campaign.spec import parse_campaign
from tests.helpers import run_cli, write_spec

CAMPAIGN = Path(__file__).resolve().parent.parent / "drifteval" / "campaign"
MODULES = sorted(p for p in CAMPAIGN.rglob("*.py"))
SPEC = """
[campaign]
name = "layout"
seed = 3
[scenario]
kind = "s2"
distance_m = 150
[ice]
sets = 2
patches = [ { axle = "front", start_m = 30, length_m = { uniform = [5, 15] }, mu = 0.1 } ]
[grid]
controller = ["esc"]
v_ref_mps = [20]
"""


def _module(path: Path) -> str:
    parts = list(path.relative_to(CAMPAIGN.parent.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _deprecations(call) -> list[str]:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        call()
    return [str(w.message) for w in caught if issubclass(w.category, DeprecationWarning)]


# -- the modules ---------------------------------------------------------------------------


def test_the_spec_is_a_package_of_modules_under_700_lines():
    spec = CAMPAIGN / "spec"
    names = {p.stem for p in spec.glob("*.py")}
    assert {"__init__", "types", "models", "checks", "sets", "controllers", "beliefs"} <= names
    long = [p.name for p in spec.glob("*.py") if len(p.read_text().splitlines()) > 700]
    assert long == []
    assert len((CAMPAIGN / "expand.py").read_text().splitlines()) < 700


def test_the_spec_package_exports_what_the_module_did():
    import drifteval.campaign.spec as spec

    assert all(hasattr(spec, name) for name in spec.__all__)
    assert spec.Choice is importlib.import_module("drifteval.campaign.spec.types").Choice


def test_the_seeding_is_numpys_first_draw():
    from drifteval.campaign import expand, seeding

    assert expand.first_randoms is seeding.first_randoms  # the old path
    assert "SeedSequence" in seeding.__doc__ and "Why it exists" in seeding.__doc__
    got = seeding.first_randoms((11,), range(5, 9), (2, 1))
    assert got == [np.random.default_rng([11, i, 2, 1]).random() for i in range(5, 9)]
    assert seeding.first_randoms_hold()


def test_no_function_of_the_campaign_layer_is_over_80_lines():
    long = []
    for path in MODULES:
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                if node.end_lineno - node.lineno + 1 > 80:
                    long.append(f"{_module(path)}.{node.name}")
    assert long == []


def test_no_underscore_name_is_imported_between_campaign_modules():
    found = []
    for path in MODULES:
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith(
                    "drifteval.campaign"):
                found += [f"{_module(path)}: {node.module}.{a.name}" for a in node.names
                          if a.name.startswith("_") and not a.name.startswith("__")]
    assert found == []


def test_the_package_docstring_names_every_module():
    import drifteval.campaign as campaign

    missing = [m for m in map(_module, MODULES) if m != "drifteval.campaign"
               and f"~{m}`" not in campaign.__doc__]
    assert missing == []


def test_the_helpers_nobody_called_are_gone_and_the_clock_is_one():
    from drifteval.campaign import aggregate, launch as launch_module, store

    assert not hasattr(aggregate, "query")
    assert not hasattr(store.CampaignStore, "row_files")
    assert not hasattr(launch_module, "_now") and not hasattr(store, "_now")
    assert store.utc_now().endswith("+00:00")


def test_run_on_dask_worker_is_deprecated_for_run_task_remotely():
    from drifteval.campaign import pool
    from drifteval.campaign.pool.remote import run_task_remotely

    with pytest.warns(DeprecationWarning) as caught:
        assert pool.run_on_dask_worker is run_task_remotely
    assert str(caught[0].message) == deprecation_message(
        "drifteval.campaign.pool.run_on_dask_worker", "drifteval.campaign.pool.run_task_remotely")
    with pytest.raises(AttributeError):
        getattr(pool, "no_such_name")


# -- the executor ----------------------------------------------------------------------------


def test_the_executors_are_local_and_dask_and_loky_is_local():
    from drifteval.campaign.choices import EXECUTORS, executor_name

    assert EXECUTORS == ("local", "dask")
    assert executor_name("loky") == "local" and executor_name("spark") is None
    assert _deprecations(lambda: check_launch_arguments(executor="loky")) == []
    assert check_launch_arguments(executor="local") == "local"
    assert check_launch_arguments(executor="dask", scheduler="tcp://127.0.0.1:8786") == "dask"


def test_the_executors_errors_name_the_executor():
    with pytest.raises(LaunchArgumentError) as err:
        check_launch_arguments(executor="spark")
    assert err.value.argument == "executor"
    assert str(err.value) == "must be one of local, dask (got 'spark')"
    with pytest.raises(LaunchArgumentError, match="needs the executor dask"):
        check_launch_arguments(executor="local", jax_cache="/tmp/cache")
    with pytest.raises(TypeError):
        check_launch_arguments(backend="local", executor="local")


def test_the_former_names_of_the_executor_are_deprecated():
    from drifteval.campaign import choices

    message = deprecation_message("check_launch_arguments(backend=...)",
                                  "check_launch_arguments(executor=...)")
    assert _deprecations(lambda: check_launch_arguments(backend="dask")) == [message]
    assert _deprecations(lambda: check_launch_arguments("loky")) == [message]
    for old, new in (("BACKENDS", "EXECUTORS"), ("BACKEND_ALIASES", "EXECUTOR_ALIASES"),
                     ("backend_name", "executor_name")):
        with pytest.warns(DeprecationWarning) as caught:
            assert getattr(choices, old) is getattr(choices, new)
        assert str(caught[0].message) == deprecation_message(
            f"drifteval.campaign.choices.{old}", f"drifteval.campaign.choices.{new}")


def test_launch_takes_executor_and_its_former_name_backend(tmp_path):
    campaign = parse_campaign(SPEC)
    with pytest.raises(LaunchArgumentError) as err:
        launch(campaign, tmp_path, jobs=1, executor="spark")
    assert err.value.argument == "executor"
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        with pytest.raises(LaunchArgumentError) as err:
            launch(campaign, tmp_path, jobs=1, backend="spark")
    assert err.value.argument == "backend"
    assert [str(w.message) for w in caught] == [
        deprecation_message("launch(backend=...)", "launch(executor=...)")]
    assert not (tmp_path / "layout").exists()


def test_the_command_line_takes_executor(tmp_path):
    spec = write_spec(tmp_path / "c.toml", sets=1, speeds=(20,))
    for name in ("local", "loky"):
        result = run_cli("run", spec, "--results", tmp_path / "r", "--dry-run", "--executor", name)
        assert result.exit_code == 0, result.output
        assert "0 done, 1 to run" in result.output and "deprecated" not in result.output
    result = run_cli("run", spec, "--results", tmp_path / "r", "--dry-run", "--executor", "spark")
    assert result.exit_code == 2
    assert "Error: --executor must be one of local, dask (got 'spark')" in result.output
    result = run_cli("run", spec, "--results", tmp_path / "r", "--executor", "local",
                     "--scheduler", "tcp://127.0.0.1:8786")
    assert result.exit_code == 2
    assert "Error: --scheduler needs the executor dask" in result.output
    usage = run_cli("run", "--help").output
    assert "--executor" in usage and "--backend" not in usage and "<local|dask>" in usage
    assert not (tmp_path / "r").exists()


def test_the_command_lines_backend_is_deprecated(tmp_path):
    spec = write_spec(tmp_path / "c.toml", sets=1, speeds=(20,))
    result = run_cli("run", spec, "--results", tmp_path / "r", "--dry-run", "--backend", "local")
    assert result.exit_code == 0, result.output
    assert f"warning: {deprecation_message('--backend', '--executor')}" in result.stderr
    result = run_cli("run", spec, "--results", tmp_path / "r", "--dry-run", "--backend", "dask",
                     "--executor", "dask")
    assert result.exit_code == 2
    assert "Error: --backend is the former name of --executor" in result.output


# -- which controllers a parse builds --------------------------------------------------------


def test_check_controllers_true_is_deprecated_for_installed():
    from drifteval.campaign.spec import CHECK_INSTALLED
    from drifteval.campaign.spec.checks import check_campaign

    installed = parse_campaign(SPEC, check_controllers=CHECK_INSTALLED)
    message = deprecation_message("check_controllers=True", 'check_controllers="installed"')
    assert _deprecations(lambda: parse_campaign(SPEC, check_controllers=True)) == [message]
    with pytest.warns(DeprecationWarning):
        assert parse_campaign(SPEC, check_controllers=True) == installed
    for given in ("all", "installed", False):
        assert _deprecations(lambda: check_campaign(installed, check_controllers=given)) == []
    assert _deprecations(lambda: check_campaign(installed, check_controllers=True)) == [message]
    with pytest.raises(ValueError, match="check_controllers must be 'all', 'installed' or False"):
        parse_campaign(SPEC, check_controllers="some")
