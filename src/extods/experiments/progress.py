"""Progress on a terminal, drawn by ``rich``: a live line for one run, a bar with ETA for many runs or a day.

One implementation for every command that shows progress (``extods run``, ``sim``, ``sweep``, ``campaign``,
``compare``, ``operate`` and ``extods-coordinator``, also with ``--serve``). It draws only when both stdout
and stderr are terminals and ``--quiet`` was not given; it draws on stderr, and whatever the command prints
on stdout meanwhile (a day's period rows) appears above it. Anywhere else (a log file, a pipe, journald) it
draws nothing, so logs hold only the commands' own lines; :class:`RunsBar` then prints one plain line when
it starts and one when it ends (how many runs, reused, failed), which a log wants to keep.

``rich`` is a dependency of the ``server`` extra (the agent never shows progress), imported only when a
terminal is there to draw on.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Mapping
from typing import Any, TextIO

__all__ = ["RunLine", "RunsBar", "on_terminal"]


def on_terminal(quiet: bool = False) -> bool:
    """True if progress should be drawn: not ``quiet`` and both stdout and stderr are terminals."""
    if quiet:
        return False
    return all(hasattr(s, "isatty") and s.isatty() for s in (sys.stdout, sys.stderr))


def _format_duration(seconds: float) -> str:
    seconds = max(0, round(seconds))
    if seconds >= 3600:
        return f"{seconds // 3600}h{(seconds % 3600) // 60:02d}m"
    if seconds >= 60:
        return f"{seconds // 60}m{seconds % 60:02d}s"
    return f"{seconds}s"


def _rich_progress(*, bar: bool) -> Any:
    """A started ``rich.progress.Progress`` on stderr: with a bar, count and ETA, or a spinner and a line."""
    from rich.console import Console
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        SpinnerColumn,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    console = Console(file=sys.stderr)
    if bar:
        columns: tuple[Any, ...] = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                                    TextColumn("{task.fields[extra]}"), TextColumn("ETA"), TimeRemainingColumn(),
                                    TimeElapsedColumn())
    else:
        columns = (SpinnerColumn(), TextColumn("{task.description}"), TimeElapsedColumn())
    progress = Progress(*columns, console=console, transient=False, redirect_stdout=True, redirect_stderr=True)
    progress.start()
    return progress


class RunLine:
    """One run's live line (iteration, threshold, residuals, on-time updates per area); a ``ProgressFn``.

    Call it with each iteration record and the on-time counts; :meth:`close` when the run ended.
    """

    def __init__(self, label: str, *, quiet: bool = False) -> None:
        self.label = label
        self._progress = _rich_progress(bar=False) if on_terminal(quiet) else None
        self._task = None if self._progress is None else self._progress.add_task(label, total=None)

    def __call__(self, record: Any, on_time: Mapping[int, int]) -> None:
        if self._progress is None:
            return
        lu = " ".join(f"{a}:{n}" for a, n in sorted(on_time.items()))
        self._progress.update(self._task, description=(
            f"{self.label} k={record.k} thr={record.threshold_s:.3f}s primal={record.primal_residual:.2e} "
            f"dual={record.dual_residual:.2e} LU[{lu}]"))

    def close(self) -> None:
        if self._progress is not None:
            self._progress.stop()
            self._progress = None


class RunsBar:
    """A bar with ETA over a known number of steps (a sweep's runs, a day's periods); a count without a total.

    ``done`` steps were finished before (reused runs). Off a terminal it prints a plain line to ``stream``
    at the start and at the end (``plain=False``: nothing at all, for the day whose rows say it already).
    """

    def __init__(self, label: str, total: int | None, *, done: int = 0, unit: str = "runs", quiet: bool = False,
                 stream: TextIO | None = None, plain: bool = True) -> None:
        self.label, self.total, self.reused, self.unit = label, total, done, unit
        self.executed = 0
        self.failed = 0
        self.start_s = time.perf_counter()
        self.stream = stream
        self.plain = plain and not quiet
        self._progress = _rich_progress(bar=True) if on_terminal(quiet) else None
        self._task = None
        if self._progress is not None:
            self._task = self._progress.add_task(label, total=total, completed=done, extra=self._extra())
        elif self.plain:
            self._say(f"{label}: {self._count()}")

    def _extra(self) -> str:
        parts = [f"{self.reused} reused"] if self.reused else []
        parts += [f"{self.failed} failed"] if self.failed else []
        return ", ".join(parts)

    def _count(self) -> str:
        done = self.reused + self.executed
        extra = self._extra()
        of = f"/{self.total}" if self.total is not None else ""
        return f"{done}{of} {self.unit}{', ' + extra if extra else ''}"

    def _say(self, line: str) -> None:
        stream = self.stream or sys.stderr
        stream.write(line + "\n")
        stream.flush()

    def advance(self, ok: bool = True) -> None:
        """One more step finished (``ok=False``: it failed)."""
        self.executed += 1
        self.failed += 0 if ok else 1
        if self._progress is not None:
            self._progress.update(self._task, advance=1, extra=self._extra())

    def close(self) -> None:
        """The end: the bar stays on the terminal; off it, one plain line with the counts and the time taken."""
        if self._progress is not None:
            self._progress.stop()
            self._progress = None
        elif self.plain:
            self.plain = False
            self._say(f"{self.label}: {self._count()}, done in {_format_duration(time.perf_counter() - self.start_s)}")
