"""Stopping on SIGTERM and Ctrl-C, even when the signal lands inside compiled code.

Python runs a signal handler between two bytecodes of whatever Python code runs next.
When that code is a callback made from C (numba's dispatcher unpickles constants through
one), the handler's exception comes out wrapped in a ``SystemError`` ("returned a result
with an exception set"). The ``except Exception`` clauses that let one level's failure
spare the others would take that for a failure of the level, and a terminated run would
go on. So the handlers installed here also record the signal, and those clauses call
:func:`reraise_if_stopping` first, which turns any exception caught after a stop was
requested back into the stop it is.

Only the ``spinereport`` command installs the handlers (in the main thread); used as a
library, nothing here changes Python's signal handling.
"""
from __future__ import annotations

import contextlib
import signal
import threading

__all__ = ["Terminated", "handling_signals", "reraise_if_stopping", "stop_requested"]


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread so that temporary outputs are removed on the way out."""


_requested: int | None = None


def stop_requested() -> int | None:
    """The signal number (SIGTERM or SIGINT) received since the handlers were installed, or None."""
    return _requested


def _stop(signum: int) -> KeyboardInterrupt:
    return Terminated() if signum == signal.SIGTERM else KeyboardInterrupt()


def _handler(signum, frame):
    global _requested
    _requested = signum
    raise _stop(signum)


def reraise_if_stopping(exc: BaseException) -> None:
    """Raise the stop (:class:`Terminated` or ``KeyboardInterrupt``) from ``exc`` if a stop
    was requested; return otherwise, so that the caller handles ``exc`` as a failure."""
    if _requested is not None:
        raise _stop(_requested) from exc


@contextlib.contextmanager
def handling_signals():
    """Within the block, SIGTERM raises :class:`Terminated` and SIGINT ``KeyboardInterrupt``,
    and both are recorded for :func:`reraise_if_stopping`. Outside the main thread it does
    nothing. The previous handlers and state are restored on exit."""
    global _requested
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    before = _requested
    previous = {s: signal.signal(s, _handler) for s in (signal.SIGTERM, signal.SIGINT)}
    _requested = None
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
        _requested = before
