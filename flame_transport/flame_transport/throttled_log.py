"""Refusals logged without letting a flood of forged messages flood the log."""

from __future__ import annotations

import re
import threading
import time

_DETAILS = re.compile(r"'[^']*'|\d+")


class ThrottledLog:
    """Logs each kind of message at most once per `period_s`, with how many like it were held back.
    Messages of one kind differ only in their quoted names and numbers (ids, rounds, counts)."""

    def __init__(self, logger, period_s: float = 5.0):
        self._logger = logger
        self._period_s = period_s
        self._last: dict[str, tuple[float, int]] = {}  # kind -> (when last logged, held back since)
        self._lock = threading.Lock()

    def warning(self, text: str) -> None:
        self._log(self._logger.warning, text)

    def error(self, text: str) -> None:
        self._log(self._logger.error, text)

    def _log(self, emit, text: str) -> None:
        kind, now = _DETAILS.sub("", text)[:120], time.monotonic()
        with self._lock:
            last, held = self._last.get(kind, (float("-inf"), 0))
            if now - last < self._period_s:
                self._last[kind] = (last, held + 1)
                return
            self._last[kind] = (now, 0)
        emit(text + (f" ({held} more like it in the last {now - last:.0f} s)" if held else ""))
