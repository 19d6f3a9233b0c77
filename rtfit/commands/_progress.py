"""A one-line progress bar on a terminal, erased when it closes.

``desc: 45%|█████     | 90.5M/201M samples [00:02<00:03]``: redrawn in place with a
carriage return, at most every :data:`REDRAW_S` seconds (always at the end), shown only
once ``delay`` seconds have passed since it was made.
"""

from __future__ import annotations

import shutil
import time
from typing import TextIO

REDRAW_S = 0.1
WIDTH = 10  # characters of the bar itself


def _scaled(n: float) -> str:
    """``n`` with a metric suffix and 3 significant digits: 201M, 90.5M, 12.0k, 7."""
    for factor, suffix in ((1e12, "T"), (1e9, "G"), (1e6, "M"), (1e3, "k")):
        if abs(n) >= factor:
            n /= factor
            return f"{n:.3g}{suffix}" if n < 1000 else f"{n:.0f}{suffix}"
    return f"{n:.3g}" if n != int(n) else str(int(n))


def _clock(seconds: float) -> str:
    m, s = divmod(int(seconds), 60)
    h, m = divmod(m, 60)
    return f"{h:d}:{m:02d}:{s:02d}" if h else f"{m:02d}:{s:02d}"


class Bar:
    """A progress bar for ``total`` units of work written to ``file`` (a terminal)."""

    def __init__(self, total: float, desc: str, file: TextIO, unit: str = "",
                 unit_scale: bool = False, delay: float = 0.0):
        self.total = total
        self.n: float = 0
        self.desc = desc
        self.file = file
        self.unit = unit
        self.unit_scale = unit_scale
        self.delay = delay
        self._start = time.monotonic()
        self._drawn_at: float | None = None
        self._width = 0  # characters on the line now

    def __enter__(self) -> Bar:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def update(self, k: float = 1) -> None:
        self.n += k
        self.refresh(force=self.n >= self.total)

    def refresh(self, force: bool = False) -> None:
        now = time.monotonic()
        if now - self._start < self.delay:
            return
        if not force and self._drawn_at is not None and now - self._drawn_at < REDRAW_S:
            return
        self._drawn_at = now
        line = self._line(now - self._start)
        columns = shutil.get_terminal_size((80, 24)).columns
        line = line[: max(1, columns - 1)]
        self.file.write("\r" + line + " " * max(0, self._width - len(line)))
        self.file.flush()
        self._width = len(line)

    def _line(self, elapsed: float) -> str:
        share = min(1.0, self.n / self.total) if self.total else 1.0
        full = int(share * WIDTH)
        bar = "█" * full + " " * (WIDTH - full)
        count = (f"{_scaled(self.n)}/{_scaled(self.total)}" if self.unit_scale
                 else f"{self.n:g}/{self.total:g}")
        remaining = elapsed * (1 - share) / share if share > 0 else None
        eta = _clock(remaining) if remaining is not None else "?"
        return (f"{self.desc}: {int(share * 100):3d}%|{bar}| {count}{self.unit} "
                f"[{_clock(elapsed)}<{eta}]")

    def close(self) -> None:
        """Erase the line (if anything was drawn)."""
        if self._width:
            self.file.write("\r" + " " * self._width + "\r")
            self.file.flush()
            self._width = 0
