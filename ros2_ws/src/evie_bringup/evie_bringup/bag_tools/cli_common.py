"""Command-line helpers for record and replay: one-line errors, a progress line, summaries."""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable, Sequence
from typing import NoReturn, TextIO

__all__ = [
    "OneLineParser",
    "ProgressLine",
    "format_bytes",
    "format_table",
]


class OneLineParser(argparse.ArgumentParser):
    """argparse that reports a bad command line in one line (``prog: error: ...``), exit 2."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def format_bytes(n: float) -> str:
    """``1.2 MiB`` style size (binary units, as rosbag2's ``ros2 bag info`` prints)."""
    for unit in ("B", "KiB", "MiB", "GiB"):
        if abs(n) < 1024.0 or unit == "GiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024.0
    return f"{n:.1f} GiB"


def format_table(header: Sequence[str], rows: Sequence[Sequence[object]]) -> str:
    """Left-aligned text columns, numbers right-aligned, two spaces apart."""
    cells = [list(map(str, header))] + [[str(c) for c in row] for row in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(header))]
    numeric = [
        all(_is_number(row[i]) for row in rows) and bool(rows) for i in range(len(header))
    ]

    def line(row: Sequence[str]) -> str:
        return "  ".join(
            c.rjust(w) if num else c.ljust(w)
            for c, w, num in zip(row, widths, numeric, strict=True)
        ).rstrip()

    return "\n".join(line(r) for r in cells)


def _is_number(value: object) -> bool:
    if isinstance(value, int | float):
        return True
    text = str(value).replace(",", "").split(" ")[0]
    try:
        float(text)
    except ValueError:
        return False
    return True


class ProgressLine:
    """A status line on a long operation: rewritten in place on a terminal, else every ``period``.

    Parameters
    ----------
    stream : text stream
        Where to print (stderr by default, so stdout keeps only the summary).
    period : float
        [s] seconds between lines when the stream is not a terminal.
    enabled : bool
        False prints nothing (``--quiet``).
    """

    def __init__(
        self,
        stream: TextIO | None = None,
        period: float = 5.0,
        enabled: bool = True,
        monotonic: Callable[[], float] = time.monotonic,
    ) -> None:
        self._stream = stream or sys.stderr
        self._tty = bool(getattr(self._stream, "isatty", lambda: False)())
        self._period = period
        self._enabled = enabled
        self._monotonic = monotonic
        self._last = -1e18
        self._width = 0

    def show(self, text: str) -> None:
        """Print ``text`` now (terminal) or if ``period`` has passed since the last line."""
        if not self._enabled:
            return
        if self._tty:
            self._stream.write("\r" + text.ljust(self._width))
            self._width = len(text)
            self._stream.flush()
            return
        now = self._monotonic()
        if now - self._last >= self._period:
            self._last = now
            self._stream.write(text + "\n")
            self._stream.flush()

    def done(self) -> None:
        """End the in-place line so that what follows starts on a fresh line."""
        if self._enabled and self._tty and self._width:
            self._stream.write("\n")
            self._stream.flush()
            self._width = 0
