"""``--metrics HOST:PORT``, ``--status HOST:PORT`` and ``--status-token`` of the live commands
(``extods-coordinator``, ``extods run``, ``extods operate --mode live``, ``extods-agent``): docs/monitoring.md.

``observing`` checks the flags, starts the two HTTP endpoints before the run (a bad address or a refused
bind is one line, exit status 2, before any agent is contacted) and closes them after it; the command
attaches the observer it yields to its node in its ``on_node`` (one line).
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from extods.cli import signals
from extods.cli.common import usage_error


def add_observe_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("monitoring (docs/monitoring.md)")
    g.add_argument("--metrics", metavar="HOST:PORT",
                   help="serve Prometheus metrics on http://HOST:PORT/metrics (a bare PORT: 127.0.0.1; 0: any free)")
    g.add_argument("--status", metavar="HOST:PORT",
                   help="serve the live status page on http://HOST:PORT/ (and /status.json); off loopback: a token")
    g.add_argument("--status-token", metavar="TOKEN",
                   help="the status page's access token (default: $EXTODS_STATUS_TOKEN); needed off loopback")
    g.add_argument("--status-linger", type=float, default=0.0, metavar="S",
                   help="keep serving the status page S seconds after the run, with its figures (a signal ends it)")


def wanted(args: argparse.Namespace) -> bool:
    return bool(getattr(args, "metrics", None) or getattr(args, "status", None))


@contextlib.contextmanager
def observing(args: argparse.Namespace, prog: str, make: Callable[[bool], Any], *, files: Path | None = None,
              error: Callable[[str], Exception]) -> Iterator[Any]:
    """The observer ``make(metrics)`` builds, with its endpoints listening (None: neither flag given).

    ``error`` turns a one-line message into the command's usage error (exit status 2).
    """
    from extods.observe.http import TOKEN_ENV, EndpointError, metrics_endpoint, parse_endpoint, status_endpoint
    from extods.observe.metrics import MetricsUnavailable

    if not wanted(args):
        yield None
        return
    endpoints: list[Any] = []
    linger_s = getattr(args, "status_linger", 0.0) or 0.0
    try:
        if not (math.isfinite(linger_s) and linger_s >= 0):
            raise EndpointError(f"--status-linger {linger_s}: must be a number of seconds >= 0")
        metrics_at = parse_endpoint("--metrics", args.metrics) if args.metrics else None
        status_at = parse_endpoint("--status", args.status) if args.status else None
        observer = make(metrics_at is not None)
        token = args.status_token or os.environ.get(TOKEN_ENV) or None
        if metrics_at is not None:
            endpoints.append(metrics_endpoint(*metrics_at, observer.registry))
            print(f"{prog}: metrics on {endpoints[-1].url('/metrics')}", flush=True)
        if status_at is not None:
            endpoints.append(status_endpoint(*status_at, observer.snapshot, token=token, files=files))
            print(f"{prog}: status page on {endpoints[-1].url('/')}{' (with its token)' if token else ''}",
                  flush=True)
    except (EndpointError, MetricsUnavailable) as exc:
        for e in endpoints:
            e.close()
        raise error(str(exc)) from None
    try:
        yield observer
        signalled = signals.received() is not None or getattr(observer, "stopped_by_signal", False)
        if linger_s > 0 and status_at is not None and not signalled:  # a signal means: leave now
            linger(observer, prog, linger_s)
    finally:
        with contextlib.suppress(Exception):  # the run's result stands whatever a last snapshot does
            observer.finish()
        for e in endpoints:
            e.close()


def linger(observer: Any, prog: str, seconds: float) -> None:
    """``--status-linger``: the finished run's page (figures included) stays up ``seconds``; a signal ends it."""
    with contextlib.suppress(Exception):
        observer.finish()
    print(f"{prog}: the status page stays up {seconds:g} s (a signal ends it)", flush=True)
    with contextlib.suppress(KeyboardInterrupt):
        time.sleep(seconds)


def coordinator_observing(args: argparse.Namespace, prog: str, out: Path | None, label: str = "") -> Any:
    """``observing`` with a ``CoordinatorObserver`` (the figures of ``out`` are served when written)."""
    from extods.observe.coordinator import CoordinatorObserver

    return observing(args, prog, lambda metrics: CoordinatorObserver(metrics=metrics, out_dir=out, label=label),
                     files=out, error=usage_error)
