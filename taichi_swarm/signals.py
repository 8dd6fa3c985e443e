"""Signal handling of a run: SIGINT, SIGTERM and SIGHUP ask the loop to stop at the next
step (with a checkpoint); a second one stops it at once.

Several runs may be open in one process (the steppable API), opened and closed in any
order. One relay is installed for the three signals while any run is registered, and
the handlers found before the first one are put back when the last one leaves. A
signal goes to the run whose loop is running (the innermost, if loops nest through a
callback), else to every run still open (each stops at its next step or its close),
else to the handler the relay replaced (a run a script dropped without closing it is
held weakly: once collected, it no longer takes signals).
"""

from __future__ import annotations

import inspect
import signal
import weakref
from typing import Any

SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)

_registered: list[Any] = []     # the open runs' handlers (weak for bound methods), oldest first
_driving: list[Any] = []        # those whose loop is running, outermost first
_saved: dict[int, Any] = {}     # the handlers the relay replaced
_stop_only: dict[int, str] = {}  # signals that only ask a run to stop (a sweep's workers)
_installed = False


def _weak(handler: Any) -> Any:
    return weakref.WeakMethod(handler) if inspect.ismethod(handler) else (lambda: handler)


def _live(refs: list[Any]) -> Any:
    for ref in reversed(refs):
        h = ref()
        if h is not None:
            return h
    return None


def stop_only(signum: int) -> str | None:
    """The signal a run records for ``signum`` if it is one that only asks a run to stop
    (:func:`stop_only_signals`), else None."""
    return _stop_only.get(signum)


def stop_only_signals(names: dict[int, str]) -> None:
    """Make the signals of ``names`` (signal -> the name a run records) ask a run to stop
    at the end of its step as that signal would, but never at once, however many come:
    a sweep passes its interrupt on to its workers so, and a worker that a terminal's
    Ctrl-C has reached too still counts one interrupt. Between runs they are ignored."""
    _stop_only.update(names)
    for s in names:
        try:
            if signal.getsignal(s) is not _relay:
                signal.signal(s, signal.SIG_IGN)
        except ValueError:                     # not in the main thread
            pass


def _relay(signum: int, frame: Any) -> None:
    h = _live(_driving)
    if h is not None:
        return h(signum, frame)
    runs = [h for h in (r() for r in _registered) if h is not None]
    if runs:                  # none is stepping: every open run stops at its next step
        stop_now = None       # (or at its close); a second signal stops them at once
        for h in runs:
            try:
                h(signum, frame)
            except KeyboardInterrupt as exc:
                stop_now = exc
        if stop_now is not None:
            raise stop_now
        return None
    if signum in _stop_only:                   # (no run to stop)
        return None
    prev = _saved.get(signum)
    if callable(prev):
        return prev(signum, frame)
    if signum == signal.SIGINT and prev != signal.SIG_IGN:
        raise KeyboardInterrupt
    if prev == signal.SIG_DFL:              # as the default action would
        signal.signal(signum, signal.SIG_DFL)
        signal.raise_signal(signum)


def install_signal_handlers(handler: Any) -> Any:
    """Register ``handler`` (called as ``handler(signum, frame)``) for SIGINT, SIGTERM
    and SIGHUP (and the :func:`stop_only_signals`); returns the token
    :func:`restore_signal_handlers` takes. The relay is put back where something else
    replaced it since (the handler saved first stays the one restored). Outside the main
    thread, where Python cannot set handlers, the relay is installed by the first
    registration made in the main thread."""
    ref = _weak(handler)
    _registered.append(ref)
    _ensure_relay()
    return ref


def _ensure_relay() -> None:
    """Install the relay where it is not the handler (first: save what it replaces; later,
    where something replaced it meanwhile: the first saved handler stays the one to put
    back). Nothing outside the main thread."""
    global _installed
    if not _installed:
        _saved.clear()
    try:
        for s in SIGNALS + tuple(_stop_only):
            cur = signal.getsignal(s)
            if cur is not _relay:            # (never the relay as its own predecessor)
                signal.signal(s, _relay)
                _saved.setdefault(s, cur if cur is not None else signal.SIG_DFL)
    except ValueError:                       # not in the main thread
        pass
    else:
        _installed = True


def restore_signal_handlers(token: Any) -> None:
    """Unregister the handler of ``token`` (again: nothing); once no open run is left,
    put back the handlers the relay replaced."""
    global _installed
    _registered[:] = [r for r in _registered if r is not token and r() is not None]
    _driving[:] = [r for r in _driving if r is not token]
    if not _registered and _installed:
        try:
            for s, h in _saved.items():
                signal.signal(s, h)
        except ValueError:                   # not in the main thread: the relay stays, and
            return                           # hands signals on to the saved handlers
        _installed = False
        _saved.clear()
        _driving.clear()


class driving:
    """``with driving(token):`` while a run's loop runs, signals go to it first."""

    def __init__(self, token: Any):
        self.token = token

    def __enter__(self) -> "driving":
        _driving.append(self.token)
        if _installed:
            _ensure_relay()                  # (put back if replaced since the run opened)
        return self

    def __exit__(self, *exc: Any) -> None:
        for i in range(len(_driving) - 1, -1, -1):
            if _driving[i] is self.token:
                del _driving[i]
                break
