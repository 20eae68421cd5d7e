"""Advisory file locks (``flock``): a campaign folder's launch lock, a worker's claim of a core and
a calibration folder's lock all take and drop theirs here.

``flock`` locks belong to the open file, so a process that dies loses them at once (no stale
lock outlives its holder) and one process's two opens are two lockers. The lock is never
waited for: a taken lock is the caller's answer (a launch refused, the next core tried).
"""

from __future__ import annotations

import fcntl
import os
from pathlib import Path


def lock_fd(fd: int, *, shared: bool = False) -> bool:
    """Take the lock of the open file ``fd`` (exclusive, or ``shared``); False if another open
    file holds a lock that excludes it (``fd`` stays open, to read who)."""
    try:
        fcntl.flock(fd, (fcntl.LOCK_SH if shared else fcntl.LOCK_EX) | fcntl.LOCK_NB)
    except OSError:
        return False
    return True


def try_lock(path: str | Path, *, shared: bool = False, create: bool = True,
             mode: int = 0o644) -> int | None:
    """An open file descriptor of ``path`` holding its lock (:func:`lock_fd`), or None if it is
    taken. ``create``: make the file if missing (else FileNotFoundError); OSError if it cannot
    be opened."""
    fd = os.open(path, (os.O_RDWR | os.O_CREAT) if create else os.O_RDONLY, mode)
    if lock_fd(fd, shared=shared):
        return fd
    os.close(fd)
    return None


def unlock(fd: int) -> None:
    """Drop the lock held by ``fd`` and close it."""
    try:
        fcntl.flock(fd, fcntl.LOCK_UN)
    finally:
        os.close(fd)
