"""Regenerate the feeder files under feeders/ from the reference OpenDSS models.

Usage: python scripts/import_feeders.py [--src DIR] [--only NAME]

Writes feeders/ieee13.json, feeders/ieee123.json, feeders/ieee34.json, feeders/smartds.json and
feeders/ieee9500.json.gz (6.6 MB of JSON, gzip-compressed to 0.44 MB; configs/ieee9500_20area.toml reads it).
All of them are committed: a fresh clone runs every config without this script.

DIR holds the reference OpenDSS models (default: ../shared/feeders-src beside the repository). Each
feeder is imported with the project's importer, written, exported again, and the export's AC solution
is compared node by node with OpenDSS's solution of the original model; the script prints that error.
"""

from __future__ import annotations

import argparse
import sys
import warnings
from dataclasses import dataclass
from pathlib import Path

from extods.feeder.dss import dss_solution_of, import_dss, solve_dss
from extods.feeder.model import save_feeder

REPO = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class FeederSource:
    """Where a committed feeder comes from and how its base case is solved."""

    out_name: str
    master: str
    open_switches: tuple[str, ...] = ()
    bus_coords: str | None = None
    compressed: bool = False  # written as OUT_NAME.json.gz (the feeder loader reads it as it is)

    @property
    def file_name(self) -> str:
        return f"{self.out_name}.json.gz" if self.compressed else f"{self.out_name}.json"


FEEDERS = (
    FeederSource("ieee13", "ieee13/IEEE13Nodeckt.dss"),
    # Run_IEEE123Bus.DSS opens the two normally-open tie switches before solving
    FeederSource("ieee123", "ieee123/IEEE123Master.dss", ("sw7", "sw8"), "ieee123/BusCoords.dat"),
    FeederSource("ieee34", "ieee34/ieee34Mod1.dss", (), "ieee34/IEEE34_BusXY.csv"),
    # a SMART-DS feeder: 13 split-phase service transformers with 120/240 V secondaries, 6 PVSystems
    FeederSource("smartds", "smartds-small/opendss/Master.dss"),
    # its master opens the normally-open switches itself and loads its own coordinates
    FeederSource("ieee9500", "ieee9500/Master-unbal-initial-config.dss", compressed=True),
)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--src", type=Path, default=REPO.parent / "shared" / "feeders-src",
                        help="folder with the reference OpenDSS models (default: %(default)s)")
    parser.add_argument("--out", type=Path, default=REPO / "feeders", help="output folder (default: %(default)s)")
    parser.add_argument("--only", default="", help="write only the feeder of this name (ieee13, ieee123, ieee34, ...)")
    args = parser.parse_args(argv)
    if not args.src.is_dir():
        print(f"import_feeders: {args.src}: no such folder (give --src)", file=sys.stderr)
        return 2
    for fs in FEEDERS:
        if args.only and fs.out_name != args.only:
            continue
        master = args.src / fs.master
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            feeder = import_dss(
                master,
                open_switches=fs.open_switches,
                name=fs.out_name,
                bus_coords=args.src / fs.bus_coords if fs.bus_coords else None,
            )
        for w in caught:
            print(f"  warning: {w.message}")
        out = args.out / fs.file_name
        save_feeder(feeder, out)
        original = solve_dss(master, commands=[f"Open Line.{sw} 1" for sw in fs.open_switches])
        exported = dss_solution_of(feeder)
        err = max(abs(exported[k] - original[k]) for k in exported)
        regs = {b.name: b.taps for b in feeder.branches if b.kind == "regulator"}
        print(
            f"{out.relative_to(REPO) if out.is_relative_to(REPO) else out}: {len(feeder.buses)} buses, "
            f"{len(feeder.branches)} branches, {len(feeder.loads)} loads, {len(feeder.capacitors)} capacitors; "
            f"export vs original OpenDSS: max |dV| {err:.2e} pu over {len(exported)} nodes; "
            f"V {min(exported.values()):.4f}-{max(exported.values()):.4f} pu"
        )
        print(f"  regulator taps: {regs}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
