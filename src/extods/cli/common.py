"""Pieces several commands share: policy selection, impairment loading."""

from __future__ import annotations

import argparse
import os
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING

from extods.errors import ExtodsError, InputError

if TYPE_CHECKING:  # annotations only: the agent's start-up does not load the case's pydantic models
    from extods.case.config import CaseConfig


class UsageError(ExtodsError):
    """A bad command line or configuration: printed as one line, exit status 2."""


def usage_error(message: str) -> Exception:
    return UsageError(message)


# The server side's libraries (``pip install "extods[server]"``): an agent never needs them.
SERVER_MODULES = {
    "cvxpy": "cvxpy",
    "sklearn": "scikit-learn",
    "networkx": "networkx",
    "opendssdirect": "OpenDSSDirect.py",
    "matplotlib": "matplotlib",
}


def server_module_missing(exc: ModuleNotFoundError) -> str | None:
    """The one-line message for a missing server-side library, None if ``exc`` is about another module."""
    top = (exc.name or "").split(".")[0]
    if top not in SERVER_MODULES:
        return None
    return (f"this command needs {SERVER_MODULES[top]}, which is part of the server side: "
            f'install extods[server] (pip install ".[server]" in a checkout, or the wheel with [server]: '
            f"docs/deploy.md)")


def require_server() -> None:
    """Fail now, with the one-line message of ``server_module_missing``, if a server-side library is missing."""
    import importlib.util

    for module in SERVER_MODULES:
        if importlib.util.find_spec(module) is None:
            raise ModuleNotFoundError(f"No module named {module!r}", name=module)


def result_dir(path: str | os.PathLike[str], flag: str = "--out") -> Path:
    """The result folder of a command, made (with its parents) and proven writable before any work: a file
    in its place, a folder under /proc or /sys, no permission give one line (UsageError: exit status 2)
    naming the flag, the path and the reason, instead of a traceback when the first result is written."""
    folder = Path(path)
    if folder.exists() and not folder.is_dir():
        raise usage_error(f"{flag} {folder}: not a folder (a file of that name is there)")
    try:
        folder.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".extods-probe-", dir=folder)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise usage_error(f"{flag} {folder}: cannot write result files there ({exc.strerror or exc})") from None
    return folder


def result_file(path: str | os.PathLike[str], flag: str = "--out") -> Path:
    """A result file of a command: not a folder, and its folder made and writable (``result_dir``)."""
    file = Path(path)
    if file.is_dir():
        raise usage_error(f"{flag} {file}: is a folder (a file name is wanted)")
    result_dir(file.parent, flag=f"{flag} {file}: folder")
    return file


def positive_int(text: str) -> int:
    """An integer >= 1 for counts (``--areas``: 0 is an error, not "the config's count"; ``--reps``, ``--jobs``)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"{text!r} must be >= 1")
    return value


def add_policy_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--policy", help="threshold policy: wait-all, static, dynamic, or a spec like static:0.2 "
                                    "or dynamic:thr0=0.3,batch=5 (default: the config's [policy])")
    p.add_argument("--threshold", type=float, help="static threshold in seconds (implies --policy static)")


def policy_from_args(cfg: CaseConfig, args: argparse.Namespace):  # -> ThresholdPolicy
    """--policy/--threshold over the config's [policy]; one-line UsageError on a bad choice."""
    from extods.policy import make_policy, parse_policy_spec

    try:
        if args.policy:
            name, params = parse_policy_spec(args.policy)
        elif args.threshold is not None:
            name, params = "static", {}
        else:
            name, params = cfg.policy.name, cfg.policy.params()
        if args.threshold is not None:
            if name != "static":
                raise InputError(f"--threshold goes with the static policy, not {name!r}")
            params["threshold_s"] = args.threshold
        if params.get("fit_file"):
            params["fit_file"] = str(cfg.resolve(str(params["fit_file"])))
        return make_policy(name, **params)
    except (ExtodsError, TypeError) as exc:  # TypeError: a parameter value of the wrong type
        where = "--policy" if args.policy else "--threshold" if args.threshold is not None else \
            f"{cfg.source_path or 'config'}: [policy]"
        raise usage_error(f"{where}: {exc}") from None


def load_impairment_arg(path: str | None, cfg: CaseConfig | None = None):  # -> Impairment
    from extods.impairment import Impairment, load_impairment

    chosen = path or (str(cfg.resolve(cfg.sim.impairment)) if cfg is not None and cfg.sim.impairment else None)
    if chosen is None:
        return Impairment.none()
    try:
        return load_impairment(chosen)
    except ExtodsError as exc:
        raise usage_error(str(exc).splitlines()[0]) from None


def add_objective_args(p: argparse.ArgumentParser) -> None:
    """``--objective`` and ``--band`` over the config's ``[opf]`` (docs/model.md, "Objectives")."""
    p.add_argument("--objective", choices=("voltage", "band", "weighted"),
                   help="what the OPF minimises, over the config's [opf] objective")
    p.add_argument("--band", choices=("hard", "soft"), help="the voltage band as a constraint or an exact "
                                                            "penalty, over the config's [opf] band")

