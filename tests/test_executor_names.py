"""Where the runs go, the executor: ``local`` (worker processes on this machine) or ``dask``;
``loky``, the local executor's former name, is still ``local``, and an unknown name is a
one-line error naming the executors."""

import pytest

from drifteval.campaign.choices import EXECUTORS
from drifteval.campaign.errors import LaunchArgumentError
from drifteval.campaign.launch import check_launch_arguments
from tests.helpers import run_cli, write_spec


def test_the_executors_are_local_and_dask():
    assert EXECUTORS == ("local", "dask")
    assert check_launch_arguments() == "local"  # the default
    assert check_launch_arguments(executor="local") == "local"
    assert check_launch_arguments(executor="dask", scheduler="tcp://127.0.0.1:8786") == "dask"


def test_loky_is_an_alias_of_local():
    assert check_launch_arguments(executor="loky") == "local"
    with pytest.raises(LaunchArgumentError, match="needs the executor dask"):
        check_launch_arguments(executor="loky", scheduler="tcp://127.0.0.1:8786")


@pytest.mark.parametrize("argument", ["scheduler", "jax_cache"])
def test_the_dask_options_need_the_dask_executor_even_by_default(argument):
    with pytest.raises(LaunchArgumentError) as err:
        check_launch_arguments(**{argument: "tcp://127.0.0.1:8786"})
    assert (err.value.argument, str(err.value)) == (argument, "needs the executor dask")


def test_an_unknown_executor_names_local_and_dask():
    with pytest.raises(LaunchArgumentError) as err:
        check_launch_arguments(executor="spark")
    assert err.value.argument == "executor"
    assert str(err.value).endswith("must be one of local, dask (got 'spark')")


@pytest.mark.parametrize("executor", ["local", "loky"])
def test_the_command_line_accepts_local_and_its_alias_loky(tmp_path, executor):
    spec = write_spec(tmp_path / "c.toml", sets=1, speeds=(20,))
    result = run_cli("run", spec, "--results", tmp_path / "r", "--dry-run", "--executor", executor)
    assert result.exit_code == 0, result.output
    assert "0 done, 1 to run" in result.output
    assert not (tmp_path / "r").exists()


def test_the_command_line_names_local_and_dask_for_an_unknown_executor(tmp_path):
    spec = write_spec(tmp_path / "c.toml", sets=1, speeds=(20,))
    result = run_cli("run", spec, "--results", tmp_path / "r", "--dry-run", "--executor", "spark")
    assert result.exit_code == 2
    assert "Error: --executor must be one of local, dask (got 'spark')" in result.output
    assert "<local|dask>" in run_cli("run", "--help").output  # the choices the help shows
