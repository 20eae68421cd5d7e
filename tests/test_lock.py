"""The one file-lock helper (drifteval._lock) and its users' refusals."""

from __future__ import annotations

import pytest

from drifteval._lock import lock_fd, try_lock, unlock


def test_an_exclusive_lock_excludes_every_other_open_until_it_is_dropped(tmp_path):
    path = tmp_path / "x.lock"
    fd = try_lock(path)
    assert fd is not None
    assert try_lock(path) is None  # another open file of the same process is another locker
    assert try_lock(path, shared=True, create=False) is None
    unlock(fd)
    again = try_lock(path, shared=True, create=False)
    assert again is not None and try_lock(path, shared=True, create=False) is not None
    assert try_lock(path) is None  # a shared lock excludes an exclusive one
    unlock(again)


def test_a_missing_file_is_not_created_on_request(tmp_path):
    with pytest.raises(FileNotFoundError):
        try_lock(tmp_path / "none.lock", create=False)
    assert not (tmp_path / "none.lock").exists()


def test_lock_fd_leaves_a_refused_file_open(tmp_path):
    import os

    path = tmp_path / "y.lock"
    holder = try_lock(path)
    fd = os.open(path, os.O_RDONLY)
    assert lock_fd(fd) is False
    os.fstat(fd)  # still open, to read who holds it
    os.close(fd)
    unlock(holder)


def test_a_second_calibration_of_one_folder_is_refused(tmp_path):
    from drifteval.analysis.calibration import CalibrationError, _lock

    fd = _lock(tmp_path)
    with pytest.raises(CalibrationError, match="used by another calibration process"):
        _lock(tmp_path)
    unlock(fd)
    unlock(_lock(tmp_path))
