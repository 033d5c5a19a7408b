"""Ctrl-C (SIGINT) for long loops: stop at once, at a consistent point, never in a half-done write.

A loop that may be interrupted is run inside ``watching()`` and written as

    while ...:
        if interrupt.requested():           # a Ctrl-C arrived since the last check
            break                           # state: that of the last finished step
        try:
            with interrupt.abortable():     # a pure computation: a Ctrl-C abandons it at once
                x = expensive_pure_step(state)
        except KeyboardInterrupt:
            break                           # state: that of the last finished step
        state = update(state, x)            # bookkeeping, checkpoint: a Ctrl-C here waits for
                                            # the next check (milliseconds)

Under ``watching()`` the first Ctrl-C raises ``KeyboardInterrupt`` inside ``abortable()`` (the
step in flight is dropped) and elsewhere only sets ``requested()``; a second Ctrl-C raises
wherever it lands (a user who will not wait; checkpoints written atomically stay whole). Without
``watching()`` (library use, other code) Python's own handler applies. Only the main thread
receives signals; in other threads both helpers do nothing. A loop that is not under
``watching()`` should let ``KeyboardInterrupt`` propagate (after saving), as Python code does.
"""

from __future__ import annotations

import contextlib
import signal
import sys
import threading


class _State:
    watching = False  # the handler is installed
    requested = False  # a Ctrl-C arrived since ``watching()`` began
    hits = 0  # Ctrl-Cs since ``watching()`` began
    abortable = 0  # nesting of abortable sections


_S = _State()


def _handler(signum, frame):
    _S.requested = True
    _S.hits += 1
    if _S.abortable or _S.hits >= 2:
        raise KeyboardInterrupt
    print("\ninterrupt: stopping after this step (Ctrl-C again to stop at once)", file=sys.stderr, flush=True)


def active() -> bool:
    """True inside ``watching()`` (a loop may then stop on Ctrl-C instead of raising)."""
    return _S.watching


def requested() -> bool:
    """True once a Ctrl-C has arrived under ``watching()`` (checked between steps of a loop)."""
    return _S.watching and _S.requested


@contextlib.contextmanager
def watching():
    """Install the Ctrl-C handler of the module doc for the duration (nested: no-op)."""
    if _S.watching or threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, _handler)
    _S.watching, _S.requested, _S.hits, _S.abortable = True, False, 0, 0
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous if previous is not None else signal.default_int_handler)
        _S.watching, _S.requested, _S.hits = False, False, 0


@contextlib.contextmanager
def abortable():
    """A pure computation a Ctrl-C may abandon at once (``KeyboardInterrupt`` out of it)."""
    _S.abortable += 1
    try:
        if _S.watching and _S.requested:
            raise KeyboardInterrupt
        yield
    finally:
        _S.abortable -= 1


__all__ = ["watching", "abortable", "requested", "active"]
