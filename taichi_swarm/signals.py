"""Signal handling of a run: SIGINT, SIGTERM and SIGHUP ask the loop to stop at the next
step (with a checkpoint); a second one stops it at once."""

from __future__ import annotations

import signal
from typing import Any


def install_signal_handlers(handler: Any) -> dict[int, Any]:
    """Install ``handler`` for SIGINT, SIGTERM, SIGHUP; returns the old handlers (none
    outside the main thread, where Python cannot set them)."""
    old = {}
    try:
        for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
            old[s] = signal.signal(s, handler)
    except ValueError:  # not in the main thread
        pass
    return old


def restore_signal_handlers(old: dict[int, Any]) -> None:
    for s, h in old.items():
        signal.signal(s, h)
