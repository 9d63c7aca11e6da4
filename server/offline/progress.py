"""A small text progress bar on stderr for the offline commands (reprocess, replay, analyze).

Redraws at most ~10 times a second, only when stderr is a terminal unless ``force``; otherwise
prints a line every 10 %.  It must never write to stdout (commands may print results there).
"""

from __future__ import annotations

import sys
import time


class Progress:
    def __init__(self, label: str, *, stream=None, force: bool = False, width: int = 30):
        self.label = label
        self.stream = stream or sys.stderr
        self.tty = force or bool(getattr(self.stream, "isatty", lambda: False)())
        self.width = width
        self.t0 = time.monotonic()
        self._last_draw = 0.0
        self._last_decile = -1
        self.fraction = 0.0

    def __call__(self, fraction: float) -> None:
        self.update(fraction)

    def update(self, fraction: float, note: str = "") -> None:
        self.fraction = min(max(float(fraction), 0.0), 1.0)
        now = time.monotonic()
        if self.tty:
            if now - self._last_draw < 0.1 and self.fraction < 1.0:
                return
            self._last_draw = now
            filled = int(round(self.width * self.fraction))
            bar = "#" * filled + "-" * (self.width - filled)
            self.stream.write(f"\r{self.label} [{bar}] {self.fraction * 100:5.1f}% {now - self.t0:6.1f}s {note}")
            self.stream.flush()
        else:
            decile = int(self.fraction * 10)
            if decile > self._last_decile:
                self._last_decile = decile
                self.stream.write(f"{self.label}: {decile * 10}% ({now - self.t0:.1f} s) {note}\n")
                self.stream.flush()

    def done(self, note: str = "") -> None:
        self.update(1.0, note)
        if self.tty:
            self.stream.write("\n")
            self.stream.flush()
