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

SIGTERM is handled as Ctrl-C everywhere (``SIGNALS``); ``received()`` says which signal came, so
that a command exits 130 for SIGINT and 143 for SIGTERM. Under ``handled()`` (every command, from
``experiments.runtime.session.run_main``) both raise ``KeyboardInterrupt`` outside ``watching()``, and one that
lands where Python cannot raise it (a garbage-collector callback, a ``__del__``: printed and
dropped as "Exception ignored") is sent again, to land in the code that was running.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading
import time


class _State:
    watching = False  # the handler is installed
    requested = False  # a Ctrl-C arrived since ``watching()`` began
    hits = 0  # Ctrl-Cs since ``watching()`` began
    abortable = 0  # nesting of abortable sections


_S = _State()
SIGNALS = (signal.SIGINT, signal.SIGTERM)
_RECEIVED = {"signum": None}  # the last signal of SIGNALS that arrived under ``handled()``


def received() -> int | None:
    """The signal number (SIGINT or SIGTERM) that arrived under ``handled()``, else None."""
    return _RECEIVED["signum"]


def _raise(signum, frame):
    _RECEIVED["signum"] = signum
    raise KeyboardInterrupt


_HANDLED = {"on": False, "lock": threading.Lock()}
RESEND_S = 0.01  # [s] a dropped signal is sent again this much later (the callback that dropped it is over)


def _resend(signum):
    time.sleep(RESEND_S)
    with _HANDLED["lock"]:
        if _HANDLED["on"]:  # never after ``handled()`` is over (the caller then sees ``received()``)
            if _S.watching:
                _S.hits = max(_S.hits - 1, 0)  # the same Ctrl-C, not a second one
            os.kill(os.getpid(), signum)


def _unraisable(hook):
    """A ``sys.unraisablehook`` that sends a dropped ``KeyboardInterrupt``'s signal again from
    another thread (it is then raised in the main thread's code, out of the callback that dropped
    it) instead of printing it; other errors go to ``hook``."""

    def unraisable(info):
        if not issubclass(info.exc_type, KeyboardInterrupt) or _RECEIVED["signum"] is None:
            return hook(info)
        threading.Thread(target=_resend, args=(_RECEIVED["signum"],), daemon=True).start()

    return unraisable


@contextlib.contextmanager
def handled():
    """SIGINT and SIGTERM raise ``KeyboardInterrupt`` for the duration (``received()`` tells which),
    never dropped (module doc); a no-op outside the main thread."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    _RECEIVED["signum"] = None
    previous = {sig: signal.signal(sig, _raise) for sig in SIGNALS}
    hook, sys.unraisablehook = sys.unraisablehook, _unraisable(sys.unraisablehook)
    _HANDLED["on"] = True
    try:
        yield
    finally:
        with _HANDLED["lock"]:
            _HANDLED["on"] = False
        sys.unraisablehook = hook
        for sig, h in previous.items():
            signal.signal(sig, h if h is not None else signal.SIG_DFL)


def _handler(signum, frame):
    _RECEIVED["signum"] = signum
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
    previous = {sig: signal.signal(sig, _handler) for sig in SIGNALS}
    _S.watching, _S.requested, _S.hits, _S.abortable = True, False, 0, 0
    try:
        yield
    finally:
        for sig, h in previous.items():
            signal.signal(sig, h if h is not None else (signal.default_int_handler if sig == signal.SIGINT
                                                         else signal.SIG_DFL))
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


__all__ = ["watching", "abortable", "requested", "active", "handled", "received", "SIGNALS"]
