"""Running a coroutine on the best available event loop (uvloop when importable, else asyncio's), and
what both adapters do with an error on their receive path."""

from __future__ import annotations

import asyncio
import collections
import logging
import os
import socket
from collections.abc import Callable, Coroutine
from typing import Any, TypeVar

T = TypeVar("T")


def loop_factory() -> Callable[[], asyncio.AbstractEventLoop] | None:
    """uvloop's loop factory if uvloop is installed and EXTODS_UVLOOP is not "0", else None (asyncio's)."""
    if os.environ.get("EXTODS_UVLOOP", "1") == "0":
        return None
    try:
        import uvloop  # type: ignore[import-not-found]
    except ImportError:
        return None
    return uvloop.new_event_loop


def loop_name() -> str:
    """"uvloop" or "asyncio": which loop ``run`` will use (reported in summaries)."""
    return "asyncio" if loop_factory() is None else "uvloop"


def run(main: Coroutine[Any, Any, T]) -> T:
    """``asyncio.run(main)`` on uvloop when available."""
    with asyncio.Runner(loop_factory=loop_factory()) as runner:
        return runner.run(main)


def note_receive_error(counters: collections.Counter[str], log: logging.Logger, addr: object, exc: Exception) -> None:
    """A bug met while handling a datagram must not kill the receive path: count it, log only the first."""
    counters["receive_error"] += 1
    if counters["receive_error"] == 1:
        log.warning("error while handling a datagram from %s (further ones only counted): %s", addr, exc,
                    exc_info=log.isEnabledFor(logging.DEBUG))


def os_reason(exc: OSError) -> str:
    """``strerror`` (and the file, when the error names one) of an OSError, for one-line messages."""
    why = exc.strerror or str(exc)
    return f"{exc.filename}: {why}" if exc.filename else why


RECEIVE_BUFFER_BYTES = 4 * 1024 * 1024  # asked for; the kernel caps it (Linux: net.core.rmem_max)


def enlarge_receive_buffer(transport: asyncio.BaseTransport, size: int = RECEIVE_BUFFER_BYTES) -> int | None:
    """Ask for a ``size``-byte socket receive buffer, so that a burst of junk (a flood) queues instead of
    pushing the session's own datagrams out of a full buffer; returns the size granted (None: unknown)."""
    sock = transport.get_extra_info("socket")
    if sock is None:
        return None
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, size)
        return int(sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF))
    except OSError:
        return None
