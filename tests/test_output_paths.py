"""An output path the OS refuses is one line on stderr (exit code 2) naming the option, the path
and the reason, before any work and with nothing written: a name longer than the file system's
255 bytes (given, or derived as a report's ``<stem>_files``), a file where a folder must be, a
folder that cannot be written. A name of exactly 255 bytes is written."""

import builtins
import errno
import os
from pathlib import Path

import pytest

from drifteval._io import atomic_write
from tests.helpers import one_error_line, run_cli, write_spec

LONG = "a" * 300  # one name longer than the 255 bytes a file system allows


@pytest.fixture
def folder(one_run_folder) -> Path:
    """A finished campaign of one ESC run, with its trace: the input of the commands below."""
    return one_run_folder


@pytest.fixture
def read_only(tmp_path, monkeypatch) -> Path:
    """A folder nothing can be written in (as for a user without the right; root ignores the
    mode bits, so the refusal is the OS's error raised by the calls that create files)."""
    folder = tmp_path / "ro"
    folder.mkdir()

    def inside(path) -> bool:
        try:
            return folder in Path(os.fsdecode(path)).absolute().parents
        except TypeError:  # a file descriptor
            return False

    def refuse(path):
        raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), os.fsdecode(path))

    real_open, real_os_open, real_mkdir = builtins.open, os.open, os.mkdir

    def guarded_open(file, mode="r", *args, **kwargs):
        if inside(file) and any(c in mode for c in "wax+"):
            refuse(file)
        return real_open(file, mode, *args, **kwargs)

    def guarded_os_open(path, flags, *args, **kwargs):
        if inside(path) and flags & (os.O_WRONLY | os.O_RDWR | os.O_CREAT):
            refuse(path)
        return real_os_open(path, flags, *args, **kwargs)

    def guarded_mkdir(path, *args, **kwargs):
        if inside(path):
            refuse(path)
        return real_mkdir(path, *args, **kwargs)

    monkeypatch.setattr(builtins, "open", guarded_open)
    monkeypatch.setattr(os, "open", guarded_os_open)
    monkeypatch.setattr(os, "mkdir", guarded_mkdir)
    return folder


def test_an_output_name_too_long_is_one_line_before_any_work(folder, tmp_path):
    trace = next((folder / "traces").glob("*.parquet"))
    for args, option in (
        (["report", folder, "-o", tmp_path / f"{LONG}.html"], "--output"),
        (["plot", "campaign", folder, "-o", tmp_path / LONG / "figures"], "--output"),
        (["plot", "trace", trace, "-o", tmp_path / f"{LONG}.png"], "--output"),
        (["analyze", "stability", trace, "-o", tmp_path / f"{LONG}.parquet"], "--output"),
        (["simulate", "--trace", tmp_path / f"{LONG}.parquet"], "--trace"),
        (["calibrate", "nope.toml", "--results", tmp_path / LONG], "--results"),
    ):
        line = one_error_line(run_cli(*args), f"Error: {option} cannot be written: File name "
                                              f"too long (a name of ")
        assert "bytes, 255 allowed, in '" in line and LONG in line
    assert list(tmp_path.iterdir()) == []


def test_a_results_folder_or_campaign_name_too_long_is_one_line(tmp_path):
    spec = write_spec(tmp_path / "c.toml")
    line = one_error_line(run_cli("run", spec, "--results", tmp_path / LONG))
    assert line.startswith("Error: --results cannot be written: File name too long (a name of "
                           "300 bytes, 255 allowed, in '") and LONG in line
    spec = write_spec(tmp_path / "long.toml", name=LONG)
    line = one_error_line(run_cli("run", spec, "--results", tmp_path / "r"))
    assert "[campaign].name: must be a folder name" in line and "(at most 100" in line
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.toml", "long.toml"]


def test_a_derived_name_too_long_is_one_line(folder, tmp_path):
    # the page's name fits, the folder of its figures beside it (<stem>_files) does not
    page = tmp_path / f"{'b' * 250}.html"
    line = one_error_line(run_cli("report", folder, "-o", page))
    files = tmp_path / f"{'b' * 250}_files"
    assert line == f"Error: --output cannot write {files}: File name too long"


def test_an_output_folder_in_the_way_or_not_writable_is_one_line(folder, tmp_path, read_only):
    trace = next((folder / "traces").glob("*.parquet"))
    afile = tmp_path / "afile"
    afile.write_text("x")
    for args, expected in (
        (["plot", "trace", trace, "-o", afile / "x.png"],
         f"Error: --output cannot write {afile / 'x.png'}: {afile} is a file, not a folder"),
        (["analyze", "stability", trace, "-o", afile / "x.parquet"],
         f"Error: --output cannot write {afile / 'x.parquet'}: {afile} is a file, not a folder"),
        (["plot", "campaign", folder, "-o", afile / "figures"],
         f"Error: --output cannot write {afile / 'figures'}: Not a directory"),
        (["report", folder, "-o", read_only / "report.html"],
         f"Error: --output cannot write {read_only / 'report_files'}: Permission denied"),
        (["report", folder, "-o", read_only / "report.html", "--no-trace-figures"],
         f"Error: --output cannot write {read_only / 'report.html'}: Permission denied; what "
         f"was stored before is unchanged"),
        (["plot", "trace", trace, "-o", read_only / "x.png"],
         f"Error: --output cannot write {read_only / 'x.png'}: Permission denied"),
        (["plot", "campaign", folder, "-o", read_only / "figures"],
         f"Error: --output cannot write {read_only / 'figures'}: Permission denied"),
    ):
        assert one_error_line(run_cli(*args)) == expected
    assert afile.read_text() == "x" and list(read_only.iterdir()) == []


def test_a_file_name_of_255_bytes_is_written(tmp_path):
    # its temporary file's name is cut short to fit
    path = atomic_write(tmp_path / ("c" * 255), lambda f: f.write(b"data"))
    assert path.read_bytes() == b"data" and [p.name for p in tmp_path.iterdir()] == ["c" * 255]
