"""The umbrella command ``extods`` with one subcommand per job.

Each family of subcommands lives in its own module with a ``register(subparsers)`` function, so a
new job is added without touching the others.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Callable, Sequence

from extods import __version__
from extods.cli.common import server_module_missing
from extods.errors import ExtodsError

# Modules that contribute subcommands, in the order they appear in --help.
COMMAND_MODULES = (
    "extods.cli.feeder_cmds",
    "extods.cli.model_cmds",
    "extods.cli.sim_cmds",
    "extods.cli.run_cmds",
    "extods.cli.operate_cmds",
    "extods.cli.experiment_cmds",
    "extods.cli.plot_cmds",
    "extods.cli.trace_cmds",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="extods", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"extods {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name == name:  # that family is not part of this build
                continue
            raise
        module.register(sub)
    return parser


def run_guarded(prog: str, body: Callable[[], int | None]) -> int:
    """Run a command's body: an ExtodsError (a UsageError, a bad file or value, a live run's OS error) or an
    OSError becomes one line and exit status 2, a missing server-side library one line naming ``extods[server]``
    (exit status 2), SIGINT/SIGTERM/SIGHUP exit status 128 + n (130, 143,
    129) with one line and no traceback."""
    from extods.cli import signals

    try:
        code = int(body() or 0)
        return signals.exit_code() or code  # a signal the run handled in order (summary.json "interrupted")
    except ExtodsError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    except ModuleNotFoundError as exc:
        message = server_module_missing(exc)
        if message is None:
            raise
        print(f"{prog}: error: {message}", file=sys.stderr)
        return 2
    except signals.Interrupted as exc:
        print(f"{prog}: interrupted ({exc})", file=sys.stderr)
        return exc.exit_code
    except OSError as exc:  # the operating system refused something late (a full disk, a folder gone): one line
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"{prog}: error: {where}{exc.strerror or exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130


def main(argv: Sequence[str] | None = None) -> int:
    """The ``extods`` command. Called with ``argv`` (in-process, as tests do) the caller's signal handlers
    are restored at the end; as a program (``argv`` None) the process keeps ours until it exits."""
    from extods.cli import signals

    previous = signals.install()  # first: from here on SIGINT/SIGTERM/SIGHUP never print a traceback
    try:
        try:
            args = build_parser().parse_args(argv)
        except signals.Interrupted as exc:
            print(f"extods: interrupted ({exc})", file=sys.stderr)
            return exc.exit_code
        return run_guarded(f"extods {args.command}", lambda: args.func(args))
    finally:
        if argv is not None:
            signals.restore(previous)


if __name__ == "__main__":
    # run as ``python -m extods.cli.main``: call the imported module's main, so that UsageError is the one
    # the subcommand modules raise (this file would otherwise exist twice, as __main__ and extods.cli.main)
    from extods.cli.main import main as _main

    sys.exit(_main())
