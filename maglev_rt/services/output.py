"""What the daemon prints: one line per message, for a person or for a machine.

``text`` (default): ``maglev-rt: <message>`` on stdout for INFO, ``maglev-rt: warning:``
and ``maglev-rt: error:`` on stderr (level word coloured on a terminal only); ``json``: one
object per line on stdout (``ts`` UTC ISO 8601, ``level``, ``kind``, ``msg``, the fields).
What the user sees: README.md, "The daemon". A closed stdout or stderr (``| head``, or
``>&-``: :func:`open_closed_std_streams`) never raises: it is pointed at ``/dev/null``.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import json
import os
import sys
import threading
from typing import Any, TextIO

FORMATS = ("text", "json")

INFO, WARNING, ERROR = "info", "warning", "error"

_COLOURS = {WARNING: "\x1b[33m", ERROR: "\x1b[1;31m"}
_RESET = "\x1b[0m"


def silence_closed_stream(stream: TextIO) -> None:
    """Point ``stream``'s file descriptor at ``/dev/null`` (after a ``BrokenPipeError``), so
    neither later writes nor the interpreter's final flush raise."""
    with contextlib.suppress(OSError, ValueError, AttributeError):
        fd = os.open(os.devnull, os.O_WRONLY)
        os.dup2(fd, stream.fileno())
        os.close(fd)


def open_closed_std_streams() -> None:
    """Give a closed standard descriptor (``maglev-rt run >&-``, as some service managers
    start a process) ``/dev/null`` before anything opens: no device, socket or file then
    takes its number (a print would write into it), and the output goes nowhere."""
    for fd, name in enumerate(("stdin", "stdout", "stderr")):
        try:
            os.fstat(fd)
        except OSError:  # the lowest free number: this one (the ones below are open)
            os.open(os.devnull, os.O_RDWR)
        if getattr(sys, name) is None:  # Python found it closed at start
            setattr(sys, name, open(os.devnull, "r" if fd == 0 else "w"))  # noqa: SIM115


class Output:
    """The daemon's printer (thread-safe: the status thread and the main thread share it).

    Parameters
    ----------
    fmt : ``"text"`` or ``"json"``.
    out, err : the streams (default ``sys.stdout``, ``sys.stderr``).
    """

    def __init__(self, fmt: str = "text", out: TextIO | None = None,
                 err: TextIO | None = None) -> None:
        if fmt not in FORMATS:
            raise ValueError(f"log format {fmt!r}: expected one of {FORMATS}")
        self.fmt = fmt
        self.out = out if out is not None else sys.stdout
        self.err = err if err is not None else sys.stderr
        try:  # only warnings and errors are coloured: on a terminal, never with NO_COLOR
            self._colour = not os.environ.get("NO_COLOR") and self.err.isatty()
        except (AttributeError, ValueError):
            self._colour = False
        self._lock = threading.Lock()

    def _write(self, stream: TextIO, line: str) -> None:
        with self._lock:
            try:
                stream.write(line + "\n")
                stream.flush()
            except BrokenPipeError:
                silence_closed_stream(stream)
            except ValueError:  # closed file object
                pass

    def log(self, level: str, msg: str, kind: str = "log", **fields: Any) -> None:
        """One message; ``fields`` go into the JSON object (text shows ``msg`` only)."""
        if self.fmt == "json":
            obj = {"ts": _dt.datetime.now(_dt.UTC).isoformat(timespec="milliseconds"),
                   "level": level, "kind": kind, "msg": msg, **fields}
            self._write(self.out, json.dumps(obj, default=str))
            return
        if level == INFO:
            self._write(self.out, f"maglev-rt: {msg}")
            return
        word = f"{_COLOURS[level]}{level}{_RESET}" if self._colour else level
        self._write(self.err, f"maglev-rt: {word}: {msg}")

    def info(self, msg: str, kind: str = "log", **fields: Any) -> None:
        self.log(INFO, msg, kind, **fields)

    def warning(self, msg: str, kind: str = "log", **fields: Any) -> None:
        self.log(WARNING, msg, kind, **fields)

    def error(self, msg: str, kind: str = "log", **fields: Any) -> None:
        self.log(ERROR, msg, kind, **fields)

    def text(self, lines: str) -> None:
        """Free text for a person (the summary table); nothing in JSON mode."""
        if self.fmt == "text":
            self._write(self.out, lines)
