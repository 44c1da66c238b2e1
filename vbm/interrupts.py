"""Signals: SIGTERM handled like Ctrl-C, and a second interrupt deferred while results are saved.

The CLI calls ``install_sigterm_as_interrupt`` once; the libraries wrap each final save in
``deferred_interrupts()`` so an impatient second Ctrl-C (or a SIGTERM from a scheduler) cannot
cut run.json off a run folder that is being written. SIGKILL cannot be caught: atomic writes
then leave every file either whole or absent.
"""
from __future__ import annotations

import contextlib
import signal
import threading
from typing import Any, Iterator


def _raise_interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt(f"signal {signal.Signals(signum).name}")


def install_sigterm_as_interrupt() -> None:
    """SIGTERM raises KeyboardInterrupt in the main thread, so it stops a run as Ctrl-C does."""
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _raise_interrupt)


@contextlib.contextmanager
def deferred_interrupts() -> Iterator[None]:
    """Hold SIGINT and SIGTERM until the block ends, then raise KeyboardInterrupt if one came.

    Outside the main thread (where handlers cannot be set) the block runs unprotected.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    received: list[int] = []

    def hold(signum: int, frame: Any) -> None:
        received.append(signum)

    previous = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    for s in previous:
        signal.signal(s, hold)
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h if h is not None else signal.SIG_DFL)
    if received:
        raise KeyboardInterrupt(f"signal {signal.Signals(received[0]).name} during the save")
