"""SIGINT and SIGTERM as an exception that stops a bake where it can be resumed.

``install()`` makes the first SIGINT or SIGTERM raise :class:`Interrupted` in the main thread;
the command then exits with ``128 + signal`` (130, 143), the shell's code for a process ended
by that signal, which no finished or failed shot gives. Later signals are ignored, so that a
second Ctrl-C or a farm repeating its SIGTERM cannot break the checkpoint being written:
inside :func:`deferred` (a checkpoint write) the first signal is only noted and raised when
the block ends. A batch worker installs the handlers deferred: a signal between shots is
raised as soon as the next shot enters :func:`interruptible`, so the worker starts no new shot.
"""

from __future__ import annotations

import contextlib
import signal
from collections.abc import Iterator

SIGNALS = (signal.SIGINT, signal.SIGTERM)
CHECKPOINT_EVERY = 24
"""Frames between periodic checkpoints by default (``pipeline.run.checkpoint``; README,
Outputs), here so that the command line reads it without importing numpy."""

_pending: int | None = None   # the first signal received
_raised = False               # whether Interrupted was raised for it
_defer = 0                    # depth of deferred blocks (outside interruptible ones)


class Interrupted(KeyboardInterrupt):
    """Raised for the first SIGINT or SIGTERM. ``signum`` is the signal, ``exit_code``
    ``128 + signum``."""

    def __init__(self, signum: int):
        super().__init__(f"interrupted by {signal.Signals(signum).name}")
        self.signum = int(signum)

    @property
    def exit_code(self) -> int:
        return 128 + self.signum


def _raise_pending() -> None:
    global _raised
    if _pending is not None and not _raised and _defer == 0:
        _raised = True
        raise Interrupted(_pending)


def _handler(signum, frame) -> None:
    global _pending
    if _pending is None:
        _pending = signum
        _raise_pending()


def install(defer: bool = False) -> None:
    """Handle SIGINT and SIGTERM in this process (main thread only) as described above;
    ``defer``: as if inside :func:`deferred` until an :func:`interruptible` block."""
    global _pending, _raised, _defer
    _pending, _raised, _defer = None, False, int(defer)
    for sig in SIGNALS:
        signal.signal(sig, _handler)


def poll() -> None:
    """Raise :class:`Interrupted` for a signal received since ``install`` (outside deferred
    blocks), even one raised before: an exception raised in the handler can be swallowed
    (pxr's module loader catches and prints it when the signal lands during ``import pxr``,
    and a batch worker's pool catches its task's), and the bake must stop all the same."""
    global _raised
    if _pending is not None and _defer == 0:
        _raised = True
        raise Interrupted(_pending)


def received() -> int | None:
    """The first signal received since ``install``, or None."""
    return _pending


@contextlib.contextmanager
def deferred() -> Iterator[None]:
    """A block that a signal does not interrupt: it is raised when the block ends."""
    global _defer
    _defer += 1
    try:
        yield
    finally:
        _defer -= 1
    _raise_pending()


@contextlib.contextmanager
def interruptible() -> Iterator[None]:
    """Undo one level of deferral (the worker's) for the block; a signal received before it
    is raised on entry."""
    global _defer
    outer = _defer
    _defer = max(outer - 1, 0)
    try:
        poll()          # a worker whose last shot was interrupted starts no other
        yield
    finally:
        _defer = outer


__all__ = ["CHECKPOINT_EVERY", "SIGNALS", "Interrupted", "deferred", "install", "interruptible",
           "poll", "received"]
