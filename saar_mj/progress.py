"""A one-line progress display on a terminal (silent when stderr is not a terminal)."""

from __future__ import annotations

import os
import sys
import time


class Progress:
    def __init__(self, label: str, total: float, unit: str = "s", enabled: bool | None = None, stream=None):
        self.stream = stream or sys.stderr
        if enabled is None:  # SAAR_MJ_PROGRESS=1 forces the display, e.g. into a pipe
            enabled = self.stream.isatty() or os.environ.get("SAAR_MJ_PROGRESS") == "1"
        self.enabled = enabled
        self.label, self.total, self.unit = label, float(total), unit
        self._last = 0.0
        self._t0 = time.perf_counter()

    def __call__(self, value: float) -> None:
        if not self.enabled:
            return
        now = time.perf_counter()
        if now - self._last < 0.1 and value < self.total:
            return
        self._last = now
        frac = min(max(value / self.total, 0.0), 1.0) if self.total > 0 else 1.0
        bar = "#" * int(30 * frac)
        self.stream.write(f"\r{self.label:<10} [{bar:<30}] {value:7.2f}/{self.total:.2f} {self.unit}"
                          f"  {now - self._t0:6.1f} s wall")
        self.stream.flush()

    def close(self) -> None:
        if self.enabled:
            self.stream.write("\n")
            self.stream.flush()
