"""Signal handling of a run: SIGINT, SIGTERM and SIGHUP ask the loop to stop at the next
step (with a checkpoint); a second one stops it at once."""

from __future__ import annotations

import inspect
import signal
import weakref
from typing import Any


def install_signal_handlers(handler: Any) -> dict[int, Any]:
    """Install ``handler`` for SIGINT, SIGTERM, SIGHUP; returns the old handlers (none
    outside the main thread, where Python cannot set them). A bound method is held
    weakly (a run a script dropped without closing it can be collected, and its fields
    reused): once its object is gone, a signal goes to the handler it replaced."""
    old: dict[int, Any] = {}
    relay = handler
    if inspect.ismethod(handler):
        ref = weakref.WeakMethod(handler)

        def relay(signum: int, frame: Any) -> None:
            h = ref()
            if h is not None:
                return h(signum, frame)
            prev = old.get(signum)
            if callable(prev):
                return prev(signum, frame)
            if signum == signal.SIGINT and prev != signal.SIG_IGN:
                raise KeyboardInterrupt
            if prev == signal.SIG_DFL:          # as the default action would
                signal.signal(signum, signal.SIG_DFL)
                signal.raise_signal(signum)
    try:
        for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
            old[s] = signal.signal(s, relay)
    except ValueError:  # not in the main thread
        pass
    return old


def restore_signal_handlers(old: dict[int, Any]) -> None:
    for s, h in old.items():
        signal.signal(s, h)
