"""A device-capable controller that misbehaves, for the batch tests (tests/test_esc_batch.py).

``make_esc_die_in_worker`` is the plain ESC (so its runs go to the workers in batches), except
that the first build of it in a pool worker process while the file named by
``$DRIFTEVAL_TEST_DIE_ONCE`` does not exist creates that file and SIGKILLs the worker: a worker
killed in the middle of a batch, once. The launcher builds it too (to find the batch key) and
never dies.
"""

from __future__ import annotations

import multiprocessing
import os
import signal

from drifteval.control.esc import make_esc
from tests.fault_plugins import DIE_ONCE_MARKER


def make_esc_die_in_worker(scenario=None, **options):
    marker = os.environ.get(DIE_ONCE_MARKER)
    if marker and multiprocessing.current_process().name == "drifteval-worker":
        try:
            fd = os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            pass
        else:
            os.write(fd, str(os.getpid()).encode())
            os.close(fd)
            os.kill(os.getpid(), signal.SIGKILL)
    return make_esc(scenario, **options)


make_esc_die_in_worker.options = ()
