"""What a person sees on the terminal: one live status line, progress with an ETA, log lines.

A terminal gets one status line rewritten in place (``\\r``); log records first erase it, print
their own line, and the status line is drawn again under them, so neither breaks the other. A
stream that is not a terminal (a pipe, a file, journald) gets at most one status line per
``every`` seconds, each on its own line, and never a carriage return.
"""

from __future__ import annotations

import logging
import math
import os
import sys
import time
from pathlib import Path
from typing import Callable, Sequence, TextIO

__all__ = ["StatusLine", "Progress", "setup_logging", "format_duration", "shown_position",
           "position_text"]

_ERASE = "\r\x1b[K"


def format_duration(seconds: float) -> str:
    """``75.2`` -> ``'1m15s'``; ``9.4`` -> ``'9s'``; not finite -> ``'?'``."""
    if not math.isfinite(seconds) or seconds < 0:
        return "?"
    s = int(round(seconds))
    if s < 60:
        return f"{s}s"
    m, s = divmod(s, 60)
    if m < 60:
        return f"{m}m{s:02d}s"
    h, m = divmod(m, 60)
    return f"{h}h{m:02d}m"


def shown_position(mode: object, has_position: bool, x: Sequence[float] | None) -> Sequence[float] | None:
    """The position a person is shown (the live line, the page): None while the companion is
    waiting for the link or in PREFLIGHT, or before any position sample was accepted, never the
    zeros the state starts from."""
    from companion.safety.supervisor import Mode

    if x is None or not has_position or mode in (Mode.WAIT_LINK, Mode.PREFLIGHT):
        return None
    return x[:3]


def position_text(position: Sequence[float] | None, *, believed_error: float | None = None,
                  true_error: float | None = None) -> str:
    """``pos [..]`` and the error against the reference, labelled: *believed* is the companion's
    own estimate (what it flies on), *true* is the simulator's truth (only a bench knows it)."""
    if position is None:
        return "pos -"
    text = "pos [" + " ".join(f"{float(v):.2f}" for v in position[:3]) + "]"
    if true_error is not None and math.isfinite(true_error):
        text += f"  true error {true_error:.3f} m"
    if believed_error is not None and math.isfinite(believed_error):
        text += f"  believed error {believed_error:.3f} m"
    return text


class StatusLine:
    """One live line: redrawn in place on a terminal, one line per ``every`` s otherwise."""

    #: the line a log record must erase before it prints (one live line per process)
    active: "StatusLine | None" = None

    def __init__(self, stream: TextIO | None = None, *, every: float = 1.0,
                 clock: Callable[[], float] = time.monotonic, tty: bool | None = None) -> None:
        self.stream = stream if stream is not None else sys.stderr
        self.every = every
        self.clock = clock
        if tty is None:
            isatty = getattr(self.stream, "isatty", None)
            tty = bool(isatty and isatty())
        self.tty = tty
        self.text = ""
        self._drawn = False
        self._last_plain = -math.inf
        StatusLine.active = self

    def show(self, text: str, *, force: bool = False) -> None:
        """Set the line's text; a pipe sees it only once per ``every`` s unless ``force``."""
        self.text = text
        if self.tty:
            self.stream.write(_ERASE + text)
            self._drawn = True
            self.stream.flush()
            return
        now = self.clock()
        if force or now - self._last_plain >= self.every:
            self._last_plain = now
            self.stream.write(text + "\n")
            self.stream.flush()

    def erase(self) -> None:
        """Take the live line off the terminal (before another line is printed)."""
        if self.tty and self._drawn:
            self.stream.write(_ERASE)
            self.stream.flush()
            self._drawn = False

    def redraw(self) -> None:
        if self.tty and self.text and not self._drawn:
            self.stream.write(self.text)
            self.stream.flush()
            self._drawn = True

    def close(self) -> None:
        """End the live line: a terminal keeps its last text on a line of its own."""
        if self.tty and self._drawn:
            self.stream.write("\n")
            self.stream.flush()
            self._drawn = False
        if StatusLine.active is self:
            StatusLine.active = None

    def __enter__(self) -> "StatusLine":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class Progress:
    """``label: 12/40 (30 %), 1m05s, ETA 2m31s note`` on a :class:`StatusLine`."""

    def __init__(self, total: int, label: str, status: StatusLine | None = None, *,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.total = max(int(total), 1)
        self.label = label
        self.clock = clock
        self.status = status if status is not None else StatusLine(clock=clock)
        self.start = clock()
        self.done = 0

    def eta(self) -> float:
        """Seconds left at the mean rate so far (``inf`` before the first item)."""
        if self.done <= 0:
            return math.inf
        return (self.clock() - self.start) / self.done * (self.total - self.done)

    def line(self, note: str = "") -> str:
        pct = 100.0 * self.done / self.total
        elapsed = format_duration(self.clock() - self.start)
        text = f"{self.label}: {self.done}/{self.total} ({pct:.0f} %), {elapsed}, ETA {format_duration(self.eta())}"
        return f"{text}  {note}" if note else text

    def advance(self, n: int = 1, note: str = "") -> None:
        self.done = min(self.done + n, self.total)
        self.status.show(self.line(note), force=self.done >= self.total)

    def close(self) -> None:
        self.status.close()

    def __enter__(self) -> "Progress":
        self.status.show(self.line())
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class _LiveHandler(logging.StreamHandler):
    """A stream handler that erases the live status line before a record and redraws it after.

    Without an explicit stream it writes to whatever ``sys.stderr`` is at the time (a test
    harness may have replaced and closed the one there was at set-up)."""

    def __init__(self, stream: TextIO | None = None) -> None:
        super().__init__(stream if stream is not None else sys.stderr)
        self._follow_stderr = stream is None

    def emit(self, record: logging.LogRecord) -> None:
        if self._follow_stderr:
            self.stream = sys.stderr
        live = StatusLine.active
        if live is not None and live.stream is self.stream:
            live.erase()
            super().emit(record)
            live.redraw()
        else:
            super().emit(record)


def setup_logging(level: int = logging.INFO, stream: TextIO | None = None) -> None:
    """One prefix per line: ``LEVEL logger: message`` (warnings and errors name their level).

    INFO lines read ``logger: message``; WARNING and above ``logger: WARNING: message``.
    """
    handler = _LiveHandler(stream)
    handler.setFormatter(_Formatter())
    root = logging.getLogger()
    for h in list(root.handlers):
        root.removeHandler(h)
    root.addHandler(handler)
    root.setLevel(level)


def add_log_file(path: str | os.PathLike[str], max_bytes: int = 5_000_000, keep: int = 3) -> None:
    """Also log to ``path`` (timestamped lines, rotated at ``max_bytes``, ``keep`` old files)."""
    from logging.handlers import RotatingFileHandler

    Path(path).parent.mkdir(parents=True, exist_ok=True)
    handler = RotatingFileHandler(path, maxBytes=max_bytes, backupCount=keep, encoding="utf-8")
    handler.setFormatter(_FileFormatter())
    logging.getLogger().addHandler(handler)


class _Formatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        msg = record.getMessage()
        if record.exc_info:
            msg = f"{msg}\n{self.formatException(record.exc_info)}"
        # a module of the companion or the world is named by its own name ("supervisor", not
        # "companion.safety.supervisor"); the service's parts all log as "service"
        name = record.name.rpartition(".")[2] if record.name.startswith(("companion.", "sitl.")) else record.name
        if record.levelno >= logging.WARNING:
            return f"{name}: {record.levelname}: {msg}"
        return f"{name}: {msg}"


class _FileFormatter(_Formatter):
    """The console's line with the time in front (a log file is read later)."""

    def format(self, record: logging.LogRecord) -> str:
        return f"{self.formatTime(record)} {super().format(record)}"
