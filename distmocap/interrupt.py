"""Ctrl-C and SIGTERM handled as a user would expect: stop cleanly, leave no half-written file.

`install` routes SIGINT and SIGTERM to `Interrupted` (exit codes 130 and 143 in the CLI). Inside
`deferred()` — the frame loops, which spend their time in compiled kernels where an exception
cannot land safely — a signal only sets a flag; the loop calls `check()` between frames and stops
there. A second signal while one is pending raises at once. Inside `delegated()` — a run over
live cameras, whose source ends it cleanly on Ctrl-C — `check()` leaves the signal to the
source, which takes it (`take()`) and ends the stream; the run then commits what it has.
"""

from __future__ import annotations

import contextlib
import signal

__all__ = ["Interrupted", "install", "deferred", "delegated", "check", "take"]

_pending: int | None = None
_deferring = 0
_delegating = 0


class Interrupted(BaseException):
    """The run was interrupted by a signal (`signum`)."""

    def __init__(self, signum: int):
        self.signum = int(signum)
        super().__init__(signal.Signals(self.signum).name)

    @property
    def exit_code(self) -> int:
        return 128 + self.signum


def _handler(signum, frame):
    global _pending
    if _deferring and _pending is None:
        _pending = signum
        return
    raise Interrupted(signum)


def install():
    """Route SIGINT and SIGTERM to `Interrupted` (main thread only)."""
    signal.signal(signal.SIGINT, _handler)
    signal.signal(signal.SIGTERM, _handler)


@contextlib.contextmanager
def deferred():
    """Within the block a signal is only noted; `check()` raises it at a safe point."""
    global _deferring
    _deferring += 1
    try:
        yield
    finally:
        _deferring -= 1
    check()


@contextlib.contextmanager
def delegated():
    """Within the block `check()` does not raise: a pending signal waits for `take()`."""
    global _delegating
    _delegating += 1
    try:
        yield
    finally:
        _delegating -= 1


def check():
    """Raise `Interrupted` if a signal arrived while deferred (not within `delegated()`)."""
    global _pending
    if _pending is not None and not _delegating:
        signum, _pending = _pending, None
        raise Interrupted(signum)


def take() -> int | None:
    """The signal noted while deferred, cleared (None when none): for a loop that ends cleanly
    on Ctrl-C instead of failing (a live source stops and the run commits what it has)."""
    global _pending
    signum, _pending = _pending, None
    return signum
