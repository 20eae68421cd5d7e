"""Ctrl-C (SIGINT) and SIGTERM around a pool.

While a pool runs (:class:`StopRequest`), a request raises KeyboardInterrupt: the results that
arrived are already stored, the workers are stopped (a second Ctrl-C meanwhile does not cut that
short), and :func:`drifteval.campaign.pool.run_pool` returns with ``interrupted = True``, also
when Python dropped the KeyboardInterrupt in a finalizer. What the caller does next (the tables)
it can shield from a further Ctrl-C with :func:`defer_interrupts`.
"""

from __future__ import annotations

import signal
from contextlib import contextmanager
from typing import Any, Iterator


class StopRequest:
    """Ctrl-C (SIGINT) and SIGTERM while a pool runs: the handler raises KeyboardInterrupt
    and remembers that it did. Python drops an exception raised where it cannot propagate (a
    ``__del__`` such as pyarrow's ``ParquetWriter.__del__``, a gc callback such as JAX's; seen
    as "Exception ignored in ..."), and the campaign would then run to its end as if the key
    had never been pressed; so every backend also checks the request once a task's results
    are stored (all of a batch's, none lost), and the local pool at each wake-up too (at most
    5 s apart). With ``--jobs 1``, Dask or joblib a dropped request so takes effect when the
    task running at the time ends.

    Once the pool stops (``stopping``: the local pool's workers are being stopped), a further
    request is noted and not raised, so a second Ctrl-C cannot cut the stop short.

    Installed in the main thread only (elsewhere the handlers stay as they are); a SIGINT this
    process ignores (a background job of a non-interactive shell) stays ignored."""

    def __init__(self) -> None:
        self.requested = False
        self.stopping = False
        self.previous: dict[int, Any] = {}
        try:
            for signum in (signal.SIGINT, signal.SIGTERM):
                if signum == signal.SIGINT and signal.getsignal(signum) == signal.SIG_IGN:
                    continue
                self.previous[signum] = signal.signal(signum, self._handler)
        except ValueError:  # not the main thread
            pass

    def _handler(self, signum, frame):
        self.requested = True
        if not self.stopping:
            raise KeyboardInterrupt

    def check(self) -> None:
        """Raise the KeyboardInterrupt of a request whose own one was dropped."""
        if self.requested:
            raise KeyboardInterrupt

    def restore(self) -> None:
        for signum, handler in self.previous.items():
            # None: a handler not set from Python, which cannot be put back; the default then
            signal.signal(signum, signal.SIG_DFL if handler is None else handler)




class HeldInterrupts:
    """What :func:`defer_interrupts` noted: ``requested``, whether a Ctrl-C came."""

    def __init__(self) -> None:
        self.requested = False

    def _handler(self, signum, frame) -> None:
        self.requested = True


@contextmanager
def defer_interrupts() -> Iterator[HeldInterrupts]:
    """``with defer_interrupts() as held:`` a Ctrl-C (SIGINT) inside is noted
    (``held.requested``) instead of raised, for work a KeyboardInterrupt would only spoil:
    writing the tables after a pool (a second Ctrl-C, pressed while the first one's stop
    finishes, would otherwise end them half done, or interrupt their DuckDB query, whose error
    is no KeyboardInterrupt). The caller decides what a noted request means (e.g. a launch
    reported as interrupted). Main thread only (elsewhere nothing changes); an ignored SIGINT
    stays ignored."""
    held = HeldInterrupts()
    previous, installed = None, False
    try:
        if signal.getsignal(signal.SIGINT) != signal.SIG_IGN:
            previous, installed = signal.signal(signal.SIGINT, held._handler), True
    except ValueError:  # not the main thread
        pass
    try:
        yield held
    finally:
        if installed:  # None: a handler not set from Python, which cannot be put back
            signal.signal(signal.SIGINT, signal.SIG_DFL if previous is None else previous)
