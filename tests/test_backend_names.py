"""The pool backends' names: ``local`` (worker processes on this machine) and ``dask``; ``loky``,
the local backend's former name, is still accepted as an alias of ``local``, and an unknown name
is a one-line error naming the backends."""

import pytest

from drifteval.campaign.choices import BACKENDS
from drifteval.campaign.errors import LaunchArgumentError
from drifteval.campaign.launch import check_launch_arguments
from tests.test_campaign_runs import run_cli, write_spec


def test_the_backends_are_local_and_dask():
    assert BACKENDS == ("local", "dask")
    assert check_launch_arguments() == "local"  # the default
    assert check_launch_arguments("local") == "local"
    assert check_launch_arguments("dask", scheduler="tcp://127.0.0.1:8786") == "dask"


def test_loky_is_an_alias_of_local():
    assert check_launch_arguments("loky") == "local"
    with pytest.raises(LaunchArgumentError, match="needs the backend dask"):
        check_launch_arguments("loky", scheduler="tcp://127.0.0.1:8786")  # as local would


def test_an_unknown_backend_names_local_and_dask():
    with pytest.raises(LaunchArgumentError) as err:
        check_launch_arguments("spark")
    assert err.value.argument == "backend"
    assert str(err.value).endswith("must be one of local, dask (got 'spark')")


@pytest.mark.parametrize("backend", ["local", "loky"])
def test_the_command_line_accepts_local_and_its_alias_loky(tmp_path, backend):
    spec = write_spec(tmp_path / "c.toml", sets=1, speeds=(20,))
    result = run_cli("run", spec, "--results", tmp_path / "r", "--dry-run", "--backend", backend)
    assert result.exit_code == 0, result.output
    assert "0 done, 1 to run" in result.output
    assert not (tmp_path / "r").exists()


def test_the_command_line_names_local_and_dask_for_an_unknown_backend(tmp_path):
    spec = write_spec(tmp_path / "c.toml", sets=1, speeds=(20,))
    result = run_cli("run", spec, "--results", tmp_path / "r", "--dry-run", "--backend", "spark")
    assert result.exit_code == 2
    assert "Error: --backend must be one of local, dask (got 'spark')" in result.output
    assert "<local|dask>" in run_cli("run", "--help").output  # the choices the help shows
