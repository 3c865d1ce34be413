"""Python's cycle collector during a rank's start-up.

A rank's start-up (exec to its first progress record) imports torch and the libraries a
stage uses: some 400 000 objects that live as long as the process.  With the collector
on, every few hundred allocations start a collection, and each full one walks every
object made so far; a bare `import torch` takes 0.86 of the time without them
(docs/performance.md, "Rank start-up").  So a rank pauses the collector when it starts.
Its first progress record ends the pause: what start-up built is frozen (later full
collections skip it, and it is never collected: the few cycles an import leaves behind
stay) and the collector runs again for the work.  A program that never reports progress
gets it back after STARTUP_LIMIT_S.
"""

from __future__ import annotations

import gc
import threading

STARTUP_LIMIT_S = 120.0

_lock = threading.Lock()
_paused = False


def pause_for_startup() -> None:
    """Pause the collector until `startup_done` (or STARTUP_LIMIT_S); a collector already
    off is left to its owner."""
    global _paused
    with _lock:
        if _paused or not gc.isenabled():
            return
        gc.disable()
        _paused = True
    timer = threading.Timer(STARTUP_LIMIT_S, startup_done)
    timer.daemon = True
    timer.name = "collector-startup-limit"
    timer.start()


def startup_done() -> None:
    """End the start-up pause, if one is on: freeze what exists, collect again."""
    global _paused
    if not _paused:  # the common case, every later progress record: no lock taken
        return
    with _lock:
        if not _paused:
            return
        _paused = False
        gc.freeze()
        gc.enable()


def paused() -> bool:
    return _paused
