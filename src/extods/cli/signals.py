"""SIGINT, SIGTERM and SIGHUP for the commands that run for a while (``extods ...``, ``extods-coordinator``).

``install()`` replaces whatever dispositions the process inherited (an ``extods run ... &`` from a script
starts with SIGINT ignored) by one handler. The first signal is remembered (``received()``) and then:

- while a live run is on (``forward_to(loop, fn)`` is active) ``fn(name)`` is called on that event loop, so
  the run ends the orderly way: agents told, files closed, summary.json written with status "interrupted";
- otherwise (start-up, or between steps) ``Interrupted`` is raised where the main thread is, which unwinds
  the synchronous code through its ``finally`` blocks; ``run_guarded`` turns it into one line and 128 + n.

Later signals are remembered but raise nothing, so that a second Ctrl-C cannot break the clean-up the first
one started. ``Interrupted`` is a ``KeyboardInterrupt``: code that already handles Ctrl-C handles it too.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Callable, Iterator
from types import FrameType
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # not imported at run time: this module is loaded before anything else (cli/entry.py)
    import asyncio

HANDLED = tuple(getattr(signal, name) for name in ("SIGINT", "SIGTERM", "SIGHUP") if hasattr(signal, name))


class Interrupted(KeyboardInterrupt):
    """The process got SIGINT, SIGTERM or SIGHUP: leave, exit status 128 + signal number."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal_name(signum))
        self.signum = signum

    @property
    def exit_code(self) -> int:
        return 128 + self.signum


def signal_name(signum: int) -> str:
    try:
        return signal.Signals(signum).name
    except ValueError:
        return f"signal {signum}"


class _State:
    signum: int | None = None
    leaving = False
    target: tuple[asyncio.AbstractEventLoop, Callable[[str], None]] | None = None
    installed = False


_state = _State()


def _handler(signum: int, frame: FrameType | None) -> None:
    if _state.signum is not None:
        return  # already stopping: never interrupt the clean-up
    _state.signum = signum
    if _state.leaving:
        return  # the command is done: only the exit status changes
    target = _state.target
    if target is not None:
        loop, fn = target
        with contextlib.suppress(RuntimeError):  # the loop is closed: fall through to raising
            loop.call_soon_threadsafe(fn, signal_name(signum))
            return
    raise Interrupted(signum)


def install() -> dict[int, Any]:
    """Handle SIGINT, SIGTERM and SIGHUP here, whatever the process inherited (SIG_IGN included); returns the
    previous handlers (for ``restore``). A first call forgets a signal an earlier command of this process
    got (in-process callers restore in between); a second one keeps a signal the first has seen."""
    if threading.current_thread() is not threading.main_thread():
        return {}  # only the main thread may set handlers (a command called from a thread keeps the process's)
    if not _state.installed:
        _state.signum = None
        _state.target = None
        _state.leaving = False
    previous = {sig: signal.signal(sig, _handler) for sig in HANDLED}
    _state.installed = True
    return previous


def restore(previous: dict[int, Any]) -> None:
    """Put back the handlers ``install`` replaced (an in-process caller's)."""
    for sig, handler in previous.items():
        signal.signal(sig, handler if handler is not None else signal.SIG_DFL)
    _state.installed = False


def leaving() -> None:
    """The command has finished: from now on a signal is only recorded (``exit_code``), never raised."""
    _state.leaving = True


def installed() -> bool:
    return _state.installed


def received() -> int | None:
    """The number of the first signal this process got since ``install``, or None."""
    return _state.signum


def exit_code() -> int | None:
    """128 + the first signal's number, or None."""
    return None if _state.signum is None else 128 + _state.signum


def check() -> None:
    """Raise ``Interrupted`` if a signal came while nothing could be interrupted (a ``forward_to`` block)."""
    if _state.signum is not None:
        raise Interrupted(_state.signum)


@contextlib.contextmanager
def forward_to(loop: asyncio.AbstractEventLoop, fn: Callable[[str], None]) -> Iterator[None]:
    """While inside, a signal calls ``fn(name)`` on ``loop`` instead of raising (one that came before: at once)."""
    previous = _state.target
    _state.target = (loop, fn)
    try:
        if _state.signum is not None:
            loop.call_soon(fn, signal_name(_state.signum))
        yield
    finally:
        _state.target = previous
