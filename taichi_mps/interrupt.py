"""Ctrl-C at every moment of a run.

Some libraries catch every exception in places (Taichi has bare ``except:`` clauses that run while
kernels are defined and while it looks for torch/paddle), so a KeyboardInterrupt raised there is
lost. :func:`install` puts a SIGINT handler in place that records the signal before raising;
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


def install() -> None:
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, _handler)


def restore_after(previous) -> None:
    """Put ``previous`` back as the SIGINT handler if an import replaced it."""
    if threading.current_thread() is threading.main_thread() and signal.getsignal(signal.SIGINT) is not previous:
        signal.signal(signal.SIGINT, previous)


def check() -> None:
    if _pending:
        raise KeyboardInterrupt


def pending() -> bool:
    return _pending
