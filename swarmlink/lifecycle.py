"""Stopping a process cleanly on SIGINT/SIGTERM: every swarm process's ``main`` uses it."""

from __future__ import annotations

import contextlib
import logging
import signal
import threading
import time
from typing import Iterator

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def stop_on_signals(stop: threading.Event, signals: tuple[int, ...] = STOP_SIGNALS) -> dict[int, object]:
    """Set ``stop`` on the first of ``signals`` and ignore the rest; returns the previous
    handlers. Only in the main thread (elsewhere: nothing, an empty dict).

    The handler takes no lock: ``Event.set`` takes one, and a handler runs in the main
    thread between any two bytecodes, so a second signal landing while the first handler
    held the lock (a launcher's SIGTERM on top of the parent-death one) ran the handler
    again inside it and hung the process for good. The event is set from a thread of its
    own instead, and the first signal ignores the later ones."""
    if threading.current_thread() is not threading.main_thread():
        return {}

    def handler(_signum, _frame) -> None:
        for sig in signals:
            signal.signal(sig, signal.SIG_IGN)
        threading.Thread(target=stop.set, name="stop-on-signal", daemon=True).start()

    return {sig: signal.signal(sig, handler) for sig in signals}


@contextlib.contextmanager
def stopping_on_signals(stop: threading.Event, signals: tuple[int, ...] = STOP_SIGNALS) -> Iterator[None]:
    """``stop_on_signals`` for the duration of the block; the previous handlers come back."""
    previous = stop_on_signals(stop, signals)
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def wait_for_stop(stop: threading.Event, duration_s: float | None = None, what: str = "") -> None:
    """Block until ``stop`` is set, ``duration_s`` s have passed (None: no limit) or Ctrl-C
    (the normal way to end a foreground tool: logged as stopping ``what``)."""
    end = None if duration_s is None else time.monotonic() + duration_s
    try:
        while not stop.is_set():
            remaining = 0.2 if end is None else min(0.2, end - time.monotonic())
            if remaining <= 0:
                return
            stop.wait(remaining)
    except KeyboardInterrupt:
        logging.getLogger(__name__).info("stopping %s", what or "on Ctrl-C")
