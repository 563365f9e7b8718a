"""Refusals logged without letting a flood of forged messages flood the log."""

from __future__ import annotations

import re
import threading
import time
import weakref

_DETAILS = re.compile(r"'[^']*'|\d+")
FLUSH_EVERY_S = 1.0  # how often held-back counts are looked at, for all throttled logs of the process


class ThrottledLog:
    """Logs each kind of message at most once per `period_s`, and how many like it were held back
    (once the period is over, even if none comes after them). Messages of one kind differ only in
    their quoted names and numbers (ids, rounds, counts)."""

    def __init__(self, logger, period_s: float = 5.0):
        self._logger = logger
        self._period_s = period_s
        # kind -> [when last logged, held back since, the last one held back, how to log it]
        self._last: dict[str, list] = {}
        self._lock = threading.Lock()
        _watch(self)

    def warning(self, text: str) -> None:
        self._log(self._logger.warning, text)

    def error(self, text: str) -> None:
        self._log(self._logger.error, text)

    def _log(self, emit, text: str) -> None:
        kind, now = _DETAILS.sub("", text)[:120], time.monotonic()
        with self._lock:
            entry = self._last.get(kind)
            if entry is not None and now - entry[0] < self._period_s:
                entry[1], entry[2], entry[3] = entry[1] + 1, text, emit
                return
            held = entry[1] if entry is not None else 0
            since = now - entry[0] if entry is not None else 0.0
            self._last[kind] = [now, 0, "", emit]
        emit(text + (f" ({held} more like it in the last {since:.0f} s)" if held else ""))

    def flush(self) -> None:
        """Log the counts held back over a period now over (the last of each kind, with its count)."""
        now, due = time.monotonic(), []
        with self._lock:
            for entry in self._last.values():
                if entry[1] and now - entry[0] >= self._period_s:
                    due.append((entry[3], entry[2], entry[1], now - entry[0]))
                    entry[0], entry[1] = now, 0
        for emit, text, held, since in due:
            emit(f"{text} (and {held - 1} more like it in the last {since:.0f} s)" if held > 1 else text)


_watched: weakref.WeakSet[ThrottledLog] = weakref.WeakSet()
_watcher: list[threading.Thread] = []
_watch_lock = threading.Lock()


def _watch(log: ThrottledLog) -> None:
    """One thread per process flushes every throttled log (a fleet host has one per robot)."""
    with _watch_lock:
        _watched.add(log)
        if not _watcher:
            _watcher.append(threading.Thread(target=_flush_forever, name="throttled-log", daemon=True))
            _watcher[0].start()


def _flush_forever() -> None:
    while True:
        time.sleep(FLUSH_EVERY_S)
        with _watch_lock:
            logs = list(_watched)
        for log in logs:
            try:
                log.flush()
            except Exception:  # noqa: BLE001 - a logger failing (at shutdown) must not end the thread
                pass
