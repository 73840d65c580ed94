"""Ctrl-C at every moment of a run.

Some libraries catch every exception in places (Taichi has bare ``except:`` clauses that run while
kernels are defined and while it looks for torch/paddle), so a KeyboardInterrupt raised there is
lost. :func:`install` puts a SIGINT (and SIGTERM, SIGHUP) handler in place that records the signal before raising;
:func:`check` raises KeyboardInterrupt again at safe points when one was swallowed.
"""
from __future__ import annotations

import signal
import threading

_pending = False


def _handler(signum, frame):
    global _pending
    _pending = True
    raise KeyboardInterrupt


# SIGTERM (kill, a batch system's time limit) and SIGHUP (a closed terminal) are a Ctrl-C too: during set-up
# the run leaves nothing behind and exits 130; in the time loop the runner saves a checkpoint first
STOP_SIGNALS = tuple(getattr(signal, n) for n in ("SIGINT", "SIGTERM", "SIGHUP") if hasattr(signal, n))


def install() -> None:
    if threading.current_thread() is threading.main_thread():
        for sig in STOP_SIGNALS:
            signal.signal(sig, _handler)


def restore_after(previous) -> None:
    """Put ``previous`` back as the SIGINT handler if an import replaced it."""
    if threading.current_thread() is threading.main_thread() and signal.getsignal(signal.SIGINT) is not previous:
        signal.signal(signal.SIGINT, previous)


def check() -> None:
    if _pending:
        raise KeyboardInterrupt


def pending() -> bool:
    return _pending
