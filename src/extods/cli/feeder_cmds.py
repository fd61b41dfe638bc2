"""``extods import-dss`` and ``extods export-dss``: move feeders between OpenDSS and the extods format."""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path
from typing import Any

from extods.cli.common import UsageError
from extods.feeder.model import Feeder, FeederFormatError, load_feeder, save_feeder

# the OpenDSS modules are imported where they are used: they need the server side (extods[server])


def summary(feeder: Feeder) -> str:
    """One line counting a feeder's parts: buses, branches by kind, loads, capacitors, PVs."""
    kinds = {k: [b for b in feeder.branches if b.kind == k] for k in ("line", "switch", "regulator", "transformer")}
    n_open = sum(1 for b in kinds["switch"] if not b.closed)
    reg_phases = sum(len(b.phases) for b in kinds["regulator"])
    return (
        f"{feeder.name}: {len(feeder.buses)} buses, {len(feeder.branches)} branches "
        f"({len(kinds['line'])} lines, {len(kinds['switch'])} switches of which {n_open} open, "
        f"{len(kinds['regulator'])} regulators with {reg_phases} phases, {len(kinds['transformer'])} transformers), "
        f"{len(feeder.loads)} loads, {len(feeder.capacitors)} capacitors, {len(feeder.pvs)} PV units"
    )


def _print_warnings(command: str, caught: list[warnings.WarningMessage]) -> None:
    for w in caught:
        print(f"extods {command}: warning: {w.message}", file=sys.stderr)


def _import_dss(args: argparse.Namespace) -> int:
    from extods.feeder.dss import DssImportError, DssSolveError, import_dss

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            feeder = import_dss(
                args.master, open_switches=args.open_switch, name=args.name, bus_coords=args.bus_coords
            )
        except (DssImportError, DssSolveError) as exc:
            raise UsageError(str(exc)) from None
    _print_warnings("import-dss", caught)
    try:
        save_feeder(feeder, args.output)
    except OSError as exc:
        raise UsageError(f"{args.output}: cannot write ({exc.strerror})") from None
    print(f"{args.output}: {summary(feeder)}")
    return 0


def _export_dss(args: argparse.Namespace) -> int:
    from extods.feeder.dss import DssExportError, DssSolveError, export_dss, read_setpoints_csv, solve_dss

    try:
        feeder = load_feeder(args.feeder)
        setpoints = read_setpoints_csv(args.setpoints, feeder) if args.setpoints else None
        master = export_dss(feeder, args.output, setpoints=setpoints)
    except (FeederFormatError, DssExportError) as exc:
        raise UsageError(str(exc)) from None
    except OSError as exc:
        raise UsageError(f"{args.output}: cannot write ({exc.strerror})") from None
    line = f"{master}: {summary(feeder)}"
    if setpoints:
        line += f"; {len(setpoints)} PV setpoints"
    if args.solve:
        try:
            v = solve_dss(master)
        except DssSolveError as exc:
            raise UsageError(str(exc)) from None
        line += f"; OpenDSS: {len(v)} nodes, V {min(v.values()):.4f}-{max(v.values()):.4f} pu"
    print(line)
    return 0


def register(sub: Any) -> None:
    """Add the import-dss and export-dss subcommands."""
    p = sub.add_parser(
        "import-dss",
        help="import an OpenDSS model into a feeder JSON file",
        description="Compile and solve an OpenDSS model and write it in the extods feeder format.",
    )
    p.add_argument("master", type=Path, metavar="MASTER.dss", help="the model's master file")
    p.add_argument("-o", "--output", type=Path, required=True, metavar="FEEDER.json", help="feeder file to write")
    p.add_argument("--open-switch", action="append", default=[], metavar="NAME",
                   help="open this line before solving (repeatable), e.g. --open-switch sw7")
    p.add_argument("--name", help="feeder name (default: the OpenDSS circuit's name)")
    p.add_argument("--bus-coords", type=Path, metavar="FILE", help="OpenDSS BusCoords file to load")
    p.set_defaults(func=_import_dss)

    p = sub.add_parser(
        "export-dss",
        help="write a feeder JSON file as a self-contained OpenDSS model",
        description="Write a feeder as OpenDSS (master.dss in DIR), PV units at the given setpoints.",
    )
    p.add_argument("feeder", type=Path, metavar="FEEDER.json")
    p.add_argument("-o", "--output", type=Path, required=True, metavar="DIR", help="folder to write master.dss in")
    p.add_argument("--setpoints", type=Path, metavar="FILE", help="CSV pv,bus,phase,p_kw,q_kvar")
    p.add_argument("--solve", action="store_true", help="also solve the export and print its voltage range")
    p.set_defaults(func=_export_dss)
