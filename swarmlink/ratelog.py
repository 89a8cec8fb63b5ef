"""Rate-limited logging for hot paths (a hostile peer must not flood the log)."""

from __future__ import annotations

import logging
import threading
import time


class RateLimitedLog:
    """Logs at most one record per ``interval_s`` per topic, with the count suppressed since."""

    def __init__(self, logger: logging.Logger, interval_s: float = 5.0) -> None:
        self._logger = logger
        self._interval = interval_s
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}
        self._lock = threading.Lock()

    def warning(self, topic: str, message: str, *args) -> None:
        now = time.monotonic()
        with self._lock:
            last = self._last.get(topic)
            if last is not None and now - last < self._interval:
                self._suppressed[topic] = self._suppressed.get(topic, 0) + 1
                return
            suppressed = self._suppressed.pop(topic, 0)
            self._last[topic] = now
        suffix = f" (+{suppressed} suppressed)" if suppressed else ""
        self._logger.warning(message + suffix, *args)
