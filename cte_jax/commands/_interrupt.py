"""Ctrl-C and SIGTERM for the command line: an interrupt is never lost.

Python runs a signal handler between bytecodes of the main thread, wherever that is.
When that happens inside a callback whose exceptions Python swallows (the garbage
collector's callbacks, JAX's `_xla_gc_callback` among them, print "Exception ignored
in …"), the `KeyboardInterrupt` raised by the default handler disappears and the run
goes on to the end as if Ctrl-C had never been pressed. The handler here also records
the interrupt, and `check()` — called at every progress line and before an output
directory is moved into place — raises it again.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator

__all__ = ["Terminated", "check", "installed", "pending"]


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread so that cleanup runs as for Ctrl-C."""


_pending: int | None = None


def _raise(signum: int) -> None:
    if signum == signal.SIGTERM:
        raise Terminated()
    raise KeyboardInterrupt()


def _handler(signum, frame):  # noqa: ARG001 - signal handler signature
    global _pending
    _pending = signum
    _raise(signum)


def pending() -> int | None:
    """The signal received since `installed()` began (None when there was none)."""
    return _pending


def check() -> None:
    """Raise the interrupt again if one was received (a no-op otherwise)."""
    if _pending is not None:
        _raise(_pending)


@contextlib.contextmanager
def installed() -> Iterator[None]:
    """SIGINT and SIGTERM raise `KeyboardInterrupt` / `Terminated` and are recorded;
    the previous handlers are restored afterwards. A no-op off the main thread."""
    global _pending
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    _pending = None
    old = {s: signal.signal(s, _handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        _pending = None
