"""``--log-format text|json`` of ``extods-coordinator`` and ``extods-agent``: human lines, or one JSON object a line.

``text`` (the default) leaves every line as it is (``extods-agent: area 3: registered with ...``). ``json``
turns every line the process writes on stdout and stderr, its logging records included, into one JSON
object per line, for journald and log shippers::

    {"time": "2026-12-21T19:52:44.123Z", "level": "info", "area": 3, "event": "area 3: registered with ..."}

``time`` is the UTC wall time the line was written (ISO 8601, milliseconds), ``level`` one of ``debug``,
``info``, ``warning``, ``error``, ``area`` the area the line is about (``area N: ...`` lines; null for the
coordinator's own lines), ``event`` the line itself without the program's name. Lines on stdout are
``info``; on stderr a line is ``error`` when it says ``error:``, ``warning`` when it says ``warning``,
``debug``/``info`` for logging records of those levels, otherwise ``warning``.
"""

from __future__ import annotations

import datetime as dt
import io
import json
import logging
import re
import sys
from typing import TextIO

__all__ = ["FORMATS", "JsonLines", "install", "json_line", "restore"]

FORMATS = ("text", "json")
_AREA = re.compile(r"^areas? (\d+)\b")
_LEVEL = re.compile(r"^(?:(DEBUG|INFO|WARNING|ERROR|CRITICAL): |(error|warning): )")


def json_line(level: str, event: str, *, area: int | None = None, time_s: float | None = None) -> str:
    """One log object as a line of JSON (``area`` taken from an ``area N:`` event when not given)."""
    when = dt.datetime.now(dt.UTC) if time_s is None else dt.datetime.fromtimestamp(time_s, dt.UTC)
    if area is None:
        found = _AREA.match(event)
        area = int(found.group(1)) if found else None
    return json.dumps({"time": when.isoformat(timespec="milliseconds").replace("+00:00", "Z"), "level": level,
                       "area": area, "event": event}, ensure_ascii=False)


class JsonLines(io.TextIOBase):
    """A text stream that writes each complete line to ``target`` as a :func:`json_line` (``prog: `` cut off)."""

    def __init__(self, target: TextIO, prog: str, *, default_level: str) -> None:
        self.target = target
        self.prefix = f"{prog}: "
        self.default_level = default_level
        self._pending = ""

    def writable(self) -> bool:
        return True

    def write(self, text: str) -> int:
        self._pending += text
        *lines, self._pending = self._pending.split("\n")
        for line in lines:
            self._emit(line)
        return len(text)

    def _emit(self, line: str) -> None:
        line = line.rstrip("\r")
        if not line.strip():
            return
        event = line.removeprefix(self.prefix)
        level = self.default_level
        found = _LEVEL.match(event)
        if found:
            level = (found.group(1) or found.group(2)).lower().replace("critical", "error")
            if found.group(1):
                event = event[found.end():]
        self.target.write(json_line(level, event) + "\n")
        self.target.flush()

    def flush(self) -> None:
        self.target.flush()


def install(log_format: str, prog: str, *, level: int | None = None) -> tuple[TextIO, TextIO]:
    """Set up the process's output for ``--log-format`` (call once, after the arguments were parsed); logging
    records as ``prog: LEVEL: message`` on stderr at ``level`` (None: logging left as it is, in text). Returns
    the streams it replaced, for :func:`restore` (a command called in-process, as tests do)."""
    previous = (sys.stdout, sys.stderr)
    if log_format == "json":
        sys.stdout = JsonLines(sys.stdout, prog, default_level="info")  # type: ignore[assignment]
        sys.stderr = JsonLines(sys.stderr, prog, default_level="warning")  # type: ignore[assignment]
        level = logging.WARNING if level is None else level
    if level is not None:
        logging.basicConfig(level=level, format=f"{prog}: %(levelname)s: %(message)s", stream=sys.stderr,
                            force=True)
    return previous


def restore(previous: tuple[TextIO, TextIO]) -> None:
    """Put back the streams :func:`install` replaced (lines still pending are written first)."""
    for stream in (sys.stdout, sys.stderr):
        stream.flush()
    sys.stdout, sys.stderr = previous
