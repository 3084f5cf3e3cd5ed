"""The daemon's log lines: JSON or text on stderr, and a throttle for repeated problems.

:func:`configure_logging` is what ``motiond serve`` calls first (``log_level``,
``log_format``); :class:`JsonFormatter` writes one JSON object per line, with the
``extra`` fields of a record (``event``, ``model``, ...) as keys of their own.
:class:`ThrottledLog` keeps an unexpected problem that repeats at every message
from flooding the log: one line per kind and interval, saying how many it held back.
"""

from __future__ import annotations

import json
import logging
import math
import sys
import time
from collections import Counter
from datetime import UTC, datetime
from typing import IO, Any, Final

__all__ = ["LOG_INTERVAL", "JsonFormatter", "ThrottledLog", "configure_logging"]

#: Seconds between two log lines about the same kind of unexpected problem.
LOG_INTERVAL: Final = 10.0

_RECORD_KEYS: Final = frozenset(
    logging.LogRecord("", 0, "", 0, "", None, None).__dict__.keys() | {"message", "asctime"}
)


class JsonFormatter(logging.Formatter):
    """One JSON object per line: time, level, logger, message, extra fields, exception."""

    def format(self, record: logging.LogRecord) -> str:
        out: dict[str, Any] = {
            "time": datetime.fromtimestamp(record.created, UTC).isoformat(timespec="milliseconds"),
            "level": record.levelname.lower(),
            "logger": record.name,
            "message": record.getMessage(),
        }
        for key, value in record.__dict__.items():
            if key not in _RECORD_KEYS and not key.startswith("_"):
                out[key] = value
        if record.exc_info:
            out["exception"] = self.formatException(record.exc_info)
        return json.dumps(out, default=str, separators=(",", ":"))


def configure_logging(level: str, fmt: str, stream: IO[str] | None = None) -> None:
    """Send log records of ``level`` and above to ``stream`` (stderr) as JSON or text lines."""
    handler = logging.StreamHandler(stream or sys.stderr)
    if fmt == "json":
        handler.setFormatter(JsonFormatter())
    else:
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    handler._motiond = True  # type: ignore[attr-defined]
    root = logging.getLogger()
    for old in list(root.handlers):
        if getattr(old, "_motiond", False):  # ours from an earlier call; others stay
            root.removeHandler(old)
    root.addHandler(handler)
    root.setLevel(level.upper())


class ThrottledLog:
    """Log the exception being handled, at most once per ``stage`` and ``interval``.

    Parameters
    ----------
    logger : logging.Logger
        Where the lines go (``internal_error`` events, with their ``stage``).
    interval : float
        Seconds between two lines of one stage; the next line says how many
        were held back meanwhile.
    """

    def __init__(self, logger: logging.Logger, interval: float = LOG_INTERVAL) -> None:
        self.logger = logger
        self.interval = interval
        self._last: dict[str, float] = {}
        self._held: Counter[str] = Counter()

    def allow(self, key: str) -> int | None:
        """None: stay quiet; else the number of lines held back since the last one."""
        now = time.monotonic()
        if now - self._last.get(key, -math.inf) < self.interval:
            self._held[key] += 1
            return None
        self._last[key] = now
        return self._held.pop(key, 0)

    def exception(self, stage: str, message: str) -> None:
        """Log ``message`` and the exception being handled, unless ``stage`` spoke lately."""
        held = self.allow(stage)
        if held is None:
            return
        suffix = f" ({held} more since the last report)" if held else ""
        self.logger.exception(message + suffix, extra={"event": "internal_error", "stage": stage})
