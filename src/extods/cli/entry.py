"""The console scripts' entry points: signal handlers first, and an exit no signal can interrupt.

Importing a command module takes a noticeable time (pydantic, numpy, ...); a Ctrl-C in that time
would otherwise print a traceback, so the handlers go in before anything heavy is imported. At the
end the process leaves with ``os._exit`` once stdout and stderr are flushed: the interpreter's own
teardown restores the default dispositions, and a SIGTERM in it would kill the process instead of
giving 143. A signal that comes after the command finished still sets the exit status to 128 + n.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import sys
from collections.abc import Callable

from extods.cli import signals


def _run(prog: str, load: Callable[[], Callable[[], int]]) -> int:
    signals.install()
    try:
        code = int(load()() or 0)
        signals.leaving()  # from here a signal is only recorded
    except signals.Interrupted as exc:
        signals.leaving()
        with contextlib.suppress(OSError, ValueError):
            print(f"{prog}: interrupted ({exc})", file=sys.stderr)
        code = exc.exit_code
    except BaseException:
        # an Interrupted raised inside a compiled module's initialisation reaches us as that module's
        # ImportError (or another error): it is still the signal's doing, so it leaves as the signal does
        signum = signals.received()
        if signum is None:
            raise
        signals.leaving()
        with contextlib.suppress(OSError, ValueError):
            print(f"{prog}: interrupted ({signals.signal_name(signum)})", file=sys.stderr)
        code = 128 + signum
    with contextlib.suppress(Exception):
        logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()
    pending: set[int] = set()
    if hasattr(signal, "pthread_sigmask"):
        signal.pthread_sigmask(signal.SIG_BLOCK, signals.HANDLED)
        # a signal that came after the block is held, not handled: it counts too (a run signalled as it ends)
        pending = {int(s) for s in signal.sigpending()} & {int(s) for s in signals.HANDLED}
    late = 128 + min(pending) if pending else None
    os._exit(signals.exit_code() or late or code)  # a signal after the command finished: 128 + n all the same


def extods() -> int:
    """``extods``."""

    def load() -> Callable[[], int]:
        from extods.cli.main import main

        return main

    return _run("extods", load)


def coordinator() -> int:
    """``extods-coordinator``."""

    def load() -> Callable[[], int]:
        from extods.cli.coordinator import main

        return main

    return _run("extods-coordinator", load)


def agent() -> int:
    """``extods-agent`` (its event loop takes the signals over while it runs)."""

    def load() -> Callable[[], int]:
        from extods.cli.agent import main

        return main

    return _run("extods-agent", load)
