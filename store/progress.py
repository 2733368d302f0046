"""Live progress of a long run on stderr (``realad annotate``: frames/s, first-try validity,
regenerations, failures and ETA; ``realad embed`` words its own line) and ETA formatting. On a terminal it redraws one line; in a log file it prints a line every
``log_every`` seconds so unattended cluster jobs still show where they are."""
from __future__ import annotations

import sys
import time
from typing import TextIO


def format_eta(seconds: float) -> str:
    """``seconds`` as ``MM:SS`` or ``H:MM:SS``; ``--:--`` when unknown (NaN or infinite)."""
    if seconds != seconds or seconds == float("inf"):
        return "--:--"
    seconds = int(seconds)
    h, rem = divmod(seconds, 3600)
    m, s = divmod(rem, 60)
    return f"{h:d}:{m:02d}:{s:02d}" if h else f"{m:02d}:{s:02d}"


class Progress:
    def __init__(self, total: int, *, enabled: bool = True, stream: TextIO | None = None,
                 log_every: float = 30.0) -> None:
        self.total = total
        self.enabled = enabled
        self.stream = stream or sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.log_every = log_every
        self.start = time.monotonic()
        self._last = 0.0
        self.done = 0

    def line(self, stats: dict) -> str:
        elapsed = time.monotonic() - self.start
        rate = self.done / elapsed if elapsed > 0 else 0.0
        eta = (self.total - self.done) / rate if rate > 0 else float("inf")
        pct = 100.0 * self.done / self.total if self.total else 100.0
        both = stats.get("valid_first_try", 0)
        vft = 100.0 * both / self.done if self.done else 0.0
        return (f"annotate {self.done}/{self.total} ({pct:5.1f}%) | {rate:6.2f} frames/s | "
                f"valid first try {vft:5.1f}% | regenerations {stats.get('regenerations', 0)} | "
                f"invalid {stats.get('invalid_final', 0)} | errors {stats.get('data_errors', 0)} | "
                f"ETA {format_eta(eta)}")

    def update(self, n: int, stats: dict) -> None:
        self.done += n
        if not self.enabled:
            return
        now = time.monotonic()
        if self.tty and (now - self._last >= 0.2 or self.done >= self.total):
            self.stream.write("\r" + self.line(stats))
            self.stream.flush()
            self._last = now
        elif not self.tty and (now - self._last >= self.log_every or self.done >= self.total):
            self.stream.write(self.line(stats) + "\n")
            self.stream.flush()
            self._last = now

    def close(self) -> None:
        if self.enabled and self.tty:
            self.stream.write("\n")
            self.stream.flush()
