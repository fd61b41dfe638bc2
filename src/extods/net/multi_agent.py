"""Several areas' agents in one process: the ordinary ``LiveAgent`` runtime, instantiated once per area
on one event loop.

Nothing of the protocol is new here: each agent keeps its own UDP socket, codec (key, session,
replay window), machine, timer and solver thread, exactly as in a process of its own, so the
coordinator cannot tell the difference. The event loop only moves datagrams; each area's
``BuildArea``/``StartSolve`` run in that agent's own worker thread, so one area's solve does not wait
for another's (they share the process's cores and the GIL, which the solver releases only inside
native code). A SIGTERM stops every agent; the process ends when all of them have ended.
"""

from __future__ import annotations

import asyncio
import contextlib
import signal
from collections.abc import Callable, Sequence

from extods.errors import InputError
from extods.net.agent import LiveAgent

__all__ = ["parse_area_list", "serve_agents"]


def parse_area_list(text: str, *, option: str = "--areas") -> list[int]:
    """``"1-3,7,9-10"`` -> [1, 2, 3, 7, 9, 10]; ValueError (one line) on a bad or repeated entry."""
    out: list[int] = []
    for piece in (p.strip() for p in text.split(",")):
        if not piece:
            raise InputError(f"{option} {text!r}: empty entry")
        lo_txt, sep, hi_txt = piece.partition("-")
        try:
            lo = int(lo_txt)
            hi = int(hi_txt) if sep else lo
        except ValueError:
            raise InputError(f"{option} {text!r}: {piece!r} is not an area number or a range A-B") from None
        if not (1 <= lo < 65536 and 1 <= hi < 65536):
            raise InputError(f"{option} {text!r}: {piece!r}: area numbers are 1..65535")
        if hi < lo:
            raise InputError(f"{option} {text!r}: range {piece!r} runs downwards")
        for a in range(lo, hi + 1):
            if a in out:
                raise InputError(f"{option} {text!r}: area {a} is listed twice")
            out.append(a)
    return sorted(out)


async def serve_agents(agents: Sequence[LiveAgent], *, on_started: Callable[[], None] | None = None
                       ) -> dict[int, str]:
    """Run every agent on this loop until all have ended; area -> the reason it stopped.

    ``on_started`` is called once the SIGTERM handler is in place and the agents are starting.

    If one agent fails to start (e.g. the coordinator's name does not resolve), the others are
    stopped and the error is raised.
    """
    loop = asyncio.get_running_loop()

    def stop_all(reason: str) -> None:
        for agent in agents:
            agent.stop(reason)

    with contextlib.suppress(NotImplementedError, RuntimeError):  # not on this platform / not the main thread
        loop.add_signal_handler(signal.SIGTERM, stop_all, "SIGTERM")
    tasks = {asyncio.ensure_future(agent.run()): agent.area for agent in agents}
    if on_started is not None:
        on_started()
    try:
        done, _ = await asyncio.wait(tasks, return_when=asyncio.FIRST_EXCEPTION)
        if any(t.exception() is not None for t in done if not t.cancelled()):
            stop_all("a sibling agent failed")
        await asyncio.wait(tasks)
    finally:
        with contextlib.suppress(NotImplementedError, RuntimeError):
            loop.remove_signal_handler(signal.SIGTERM)
    for task in tasks:
        if not task.cancelled() and task.exception() is not None:
            raise task.exception()  # type: ignore[misc]
    return {area: task.result() for task, area in tasks.items()}
