"""AC power flow with OpenDSS: node voltage magnitudes of a DSS model or of an extods feeder.

This is the project's reference for checking the linearised model: export a feeder (with PV setpoints),
let OpenDSS solve the full unbalanced AC power flow, and compare voltages node by node.

The engine is the package's private one (``engine.dss_engine``).
"""

from __future__ import annotations

import tempfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from extods.errors import ExtodsError
from extods.feeder.dss.engine import MAX_CONTROL_ITER, NodeVoltages, dss_call, dss_engine, node_voltages_pu
from extods.feeder.dss.export import export_dss
from extods.feeder.dss.script import run_snapshot

if TYPE_CHECKING:
    from extods.feeder.model import Feeder

__all__ = ["DssSolveError", "NodeVoltages", "dss_solution_of", "solve_dss"]


class DssSolveError(ExtodsError, RuntimeError):
    """OpenDSS could not compile or solve a model; the message is one line naming the file."""


def solve_dss(master: str | Path, *, commands: Sequence[str] = ()) -> NodeVoltages:
    """Run ``master`` headless to its snapshot (script.py), then ``commands`` (``"Open Line.sw7 1"``), solve.

    Returns node voltages in pu.

    Controls (regulators, capacitor controls) get up to MAX_CONTROL_ITER control iterations. Raises
    DssSolveError (one line) if the file does not compile or the power flow does not converge.
    """
    master = Path(master)
    if not master.is_file():
        raise DssSolveError(f"{master}: no such file")
    with dss_engine() as dss:

        def fail(msg: str) -> DssSolveError:
            return DssSolveError(f"{master}: OpenDSS: {msg}")

        run_snapshot(dss, master, lambda cmd: dss_call(fail, lambda: dss.Text.Command(cmd)))
        if dss.Circuit.NumBuses() == 0:
            raise DssSolveError(f"{master}: defines no circuit")
        dss_call(fail, lambda: dss.Text.Command(f"Set MaxControlIter={MAX_CONTROL_ITER}"))
        for cmd in commands:
            dss_call(fail, lambda cmd=cmd: dss.Text.Command(cmd))
        dss_call(fail, dss.Solution.Solve)
        if not dss.Solution.Converged():
            raise DssSolveError(
                f"{master}: OpenDSS power flow did not converge "
                f"({dss.Solution.Iterations()} iterations, {dss.Solution.ControlIterations()} control iterations)"
            )
        return node_voltages_pu(dss)


def dss_solution_of(
    feeder: Feeder, setpoints: Mapping[tuple[str, str], tuple[float, float]] | None = None
) -> NodeVoltages:
    """Export ``feeder`` (PVs at ``setpoints``, see export_dss) to a temporary folder and solve it."""
    with tempfile.TemporaryDirectory(prefix="extods-dss-") as tmp:
        master = export_dss(feeder, Path(tmp), setpoints=setpoints)
        return solve_dss(master)
