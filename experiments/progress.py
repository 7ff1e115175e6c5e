"""A small progress bar on stderr (a line per 10 % when stderr is not a terminal)."""

from __future__ import annotations

import sys
import time


class Progress:
    """``with Progress(total, "run") as bar: bar.update(k, extra="...")``."""

    def __init__(self, total: int, label: str, *, stream=None, enabled: bool = True) -> None:
        self.total = max(1, int(total))
        self.label = label
        self.stream = stream or sys.stderr
        self.enabled = enabled
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self.t0 = time.perf_counter()
        self._last_decile = -1

    def update(self, done: int, extra: str = "") -> None:
        if not self.enabled:
            return
        frac = min(1.0, done / self.total)
        elapsed = time.perf_counter() - self.t0
        eta = elapsed / frac - elapsed if frac > 0 else float("nan")
        eta_text = f"{eta:5.1f}s" if frac > 0 else "    ?"  # no estimate before the first task ends
        text = f"{self.label} {done}/{self.total} {frac:6.1%} {elapsed:6.1f}s eta {eta_text} {extra}"
        if self.tty:
            width = 24
            filled = int(width * frac)
            self.stream.write("\r[" + "#" * filled + "." * (width - filled) + "] " + text + "\x1b[K")
            self.stream.flush()
        else:
            decile = int(frac * 10)
            if decile != self._last_decile:
                self._last_decile = decile
                self.stream.write(text.rstrip() + "\n")
                self.stream.flush()

    def __enter__(self) -> "Progress":
        return self

    def __exit__(self, *exc) -> None:
        if self.enabled and self.tty:
            self.stream.write("\n")
            self.stream.flush()
