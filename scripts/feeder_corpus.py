"""Import every OpenDSS model under a folder, check LinDist3Flow and the export against OpenDSS.

Usage: python scripts/feeder_corpus.py [--src DIR] [--only SUBSTRING]

DIR (default: ../shared/feeders-src beside the repository) is searched for masters: files that define a
circuit (``New Circuit``), other than ``Run_*`` scripts. A ``Run_*`` script in the same folder that
compiles a master gives its usual solve settings: the lines it opens (``Open Line.X``) and its bus
coordinates file (``Buscoords F``). For each master the script

1. imports it with ``import_dss`` (timed);
2. solves LinDist3Flow with every PV unit at the output OpenDSS gives it in the original model (P and Q as
   solved, per phase for a wye unit, split evenly over the phases otherwise) and compares |V| node by
   node with OpenDSS's AC solution of the original model, taps as its controls settled (the importer
   fixes them there);
3. exports the feeder (``export-dss``) with the same PV outputs, solves the export in OpenDSS and compares
   it with the original: the round-trip error.

Nodes of ungrounded delta systems (behind a transformer whose to-side winding is delta), whose
phase-to-ground voltage only stray capacitance and standby currents define, are left out of the |V| and
round-trip columns and reported in their own column (their count, then both errors).

and prints one Markdown table row per master, or the importer's one-line refusal.
"""

from __future__ import annotations

import argparse
import re
import statistics
import sys
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

from extods.feeder.dss import DssImportError, DssSolveError, dss_solution_of, import_dss, ungrounded_delta_buses
from extods.feeder.dss.engine import MAX_CONTROL_ITER, dss_engine, node_voltages_pu
from extods.feeder.dss.script import run_snapshot
from extods.feeder.model import Feeder
from extods.model.lindist import solve_powerflow

REPO = Path(__file__).resolve().parents[1]
_NEW_CIRCUIT = re.compile(r"^\s*new\s+(object\s*=\s*)?circuit\.", re.IGNORECASE | re.MULTILINE)
_COMPILE = re.compile(r"^\s*compile\s+\(?\"?([^\s\")]+)", re.IGNORECASE)
_OPEN = re.compile(r"^\s*open\s+line\.(\S+)", re.IGNORECASE)
_COORDS = re.compile(r"^\s*buscoords\s+(\S+)", re.IGNORECASE)


@dataclass
class Master:
    path: Path
    open_switches: tuple[str, ...] = ()
    bus_coords: Path | None = None


def _run_settings(folder: Path) -> dict[str, tuple[tuple[str, ...], Path | None]]:
    """{master file name (lower case): (opened lines, coordinates file)} from the folder's Run_* scripts."""
    out: dict[str, tuple[tuple[str, ...], Path | None]] = {}
    for run in sorted(folder.glob("[Rr]un_*")):
        current: str | None = None
        opened: list[str] = []
        coords: Path | None = None
        for line in run.read_text(encoding="utf-8", errors="replace").splitlines():
            if m := _COMPILE.match(line):
                if current is not None:
                    break  # a second run in the same script: keep the first
                current = Path(m.group(1)).name.lower()
            elif current is not None and (m := _OPEN.match(line)):
                opened.append(m.group(1).lower())
            elif current is not None and (m := _COORDS.match(line)):
                coords = folder / m.group(1)
        if current is not None and current not in out:
            out[current] = (tuple(opened), coords if coords and coords.is_file() else None)
    return out


def find_masters(src: Path) -> list[Master]:
    """Every file under ``src`` that defines a circuit (not a Run_* script), with its run settings."""
    masters = []
    for path in sorted(p for p in src.rglob("*") if p.suffix.lower() == ".dss" and p.is_file()):
        if path.name.lower().startswith("run_"):
            continue
        if not _NEW_CIRCUIT.search(path.read_text(encoding="utf-8", errors="replace")):
            continue
        opened, coords = _run_settings(path.parent).get(path.name.lower(), ((), None))
        masters.append(Master(path, opened, coords))
    return masters


@dataclass
class Row:
    model: str
    buses: int = 0
    nodes: int = 0
    import_s: float = 0.0
    max_err: float = float("nan")
    mean_err: float = float("nan")
    roundtrip: float = float("nan")
    floating: str = "-"
    warnings: int = 0
    refusal: str = ""


def original_solution(
    master: Master, feeder: Feeder
) -> tuple[dict[tuple[str, str], float], dict[tuple[str, str], tuple[float, float]]]:
    """OpenDSS's node voltages of the original model and the per-phase output (kW, kvar) of each PV unit."""
    with dss_engine() as dss:
        def run(cmd: str) -> None:
            dss.Text.Command(cmd)

        run_snapshot(dss, master.path, run)
        run(f"Set MaxControlIter={MAX_CONTROL_ITER}")
        for sw in master.open_switches:
            run(f"Open Line.{sw} 1")
        dss.Solution.Solve()
        if not dss.Solution.Converged():
            raise DssSolveError(f"{master.path}: OpenDSS power flow did not converge")
        voltages = node_voltages_pu(dss)
        names = {n.lower() for n in dss.Circuit.AllElementNames()}
        outputs: dict[tuple[str, str], tuple[float, float]] = {}
        for pv in feeder.pvs:
            element = next((f"{c}.{pv.name}" for c in ("pvsystem", "generator") if f"{c}.{pv.name}" in names), None)
            if element is None:
                continue
            dss.Circuit.SetActiveElement(element)
            nc = dss.CktElement.NumConductors()
            nodes = list(dss.CktElement.NodeOrder())[:nc]
            powers = dss.CktElement.Powers()
            by_node = {n: complex(powers[2 * k], powers[2 * k + 1]) for k, n in enumerate(nodes) if 1 <= n <= 3}
            phases = ["abc"[n - 1] for n in by_node]
            if dss.CktElement.NumPhases() == len(pv.phases) and sorted(phases) == sorted(pv.phases):
                for n, s_kva in by_node.items():  # one phase per conductor (wye): its own output
                    outputs[(pv.name, "abc"[n - 1])] = (-s_kva.real, -s_kva.imag)
                continue
            total = sum(by_node.values())
            for p in pv.phases:  # phase to phase, or delta: an even split, as the PV model has it
                outputs[(pv.name, p)] = (-total.real / len(pv.phases), -total.imag / len(pv.phases))
        return voltages, outputs


def check(master: Master, src: Path) -> Row:
    row = Row(str(master.path.relative_to(src)))
    t = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            feeder = import_dss(master.path, open_switches=master.open_switches, bus_coords=master.bus_coords)
        except DssImportError as exc:
            row.refusal = str(exc).replace(str(master.path), master.path.name)
            return row
    row.import_s = time.perf_counter() - t
    row.warnings = len(caught)
    row.buses = len(feeder.buses)
    row.nodes = sum(len(b.phases) for b in feeder.buses)
    try:
        original, outputs = original_solution(master, feeder)
        floating = ungrounded_delta_buses(feeder)
        lin = solve_powerflow(feeder, outputs)
        errs = {k: abs(lin[k] - original[k]) for k in lin if k in original}
        grounded = [v for k, v in errs.items() if k[0] not in floating]
        row.max_err, row.mean_err = max(grounded), statistics.fmean(grounded)
        exported = dss_solution_of(feeder, outputs)
        trips = {k: abs(exported[k] - original[k]) for k in lin if k in original and k in exported}
        row.roundtrip = max(v for k, v in trips.items() if k[0] not in floating)
        loose = [k for k in errs if k[0] in floating]
        if loose:
            row.floating = (f"{len(loose)} nodes: {max(errs[k] for k in loose):.4f} / "
                            f"{max(trips[k] for k in loose):.1e}")
    except (DssSolveError, ValueError) as exc:
        row.refusal = f"imported, but: {exc}".splitlines()[0]
    return row


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--src", type=Path, default=REPO.parent / "shared" / "feeders-src",
                        help="folder with OpenDSS models (default: %(default)s)")
    parser.add_argument("--only", default="", help="check only masters whose path contains this")
    args = parser.parse_args(argv)
    if not args.src.is_dir():
        print(f"feeder_corpus: {args.src}: no such folder (give --src)", file=sys.stderr)
        return 2
    masters = [m for m in find_masters(args.src) if args.only.lower() in str(m.path).lower()]
    if not masters:
        print(f"feeder_corpus: {args.src}: no OpenDSS master (a file with 'New Circuit')", file=sys.stderr)
        return 2
    print("| model | buses | nodes | import s | max abs dV pu | mean abs dV pu | round trip pu | "
          "ungrounded delta: max abs dV / round trip | warnings |")
    print("|---|---|---|---|---|---|---|---|---|")
    for master in masters:
        r = check(master, args.src)
        if r.refusal and not r.buses:
            print(f"| {r.model} | refused: {r.refusal} ||||||||", flush=True)
            continue
        tail = f" ({r.refusal})" if r.refusal else ""
        print(
            f"| {r.model}{tail} | {r.buses} | {r.nodes} | {r.import_s:.2f} | {r.max_err:.4f} | {r.mean_err:.4f} "
            f"| {r.roundtrip:.2e} | {r.floating} | {r.warnings} |",
            flush=True,
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
