"""AC power flow with OpenDSS: node voltage magnitudes of a DSS model or of an extods feeder.

This is the project's reference for checking the linearised model: export a feeder (with PV setpoints),
let OpenDSS solve the full unbalanced AC power flow, and compare voltages node by node.

All work happens in one private OpenDSS engine (not the global ``opendssdirect.dss`` one, so callers'
own OpenDSS state is left alone), reused across calls because every engine instance costs memory that
is not given back. Calls are serialised by a lock.
"""

from __future__ import annotations

import tempfile
import threading
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

from extods.errors import ExtodsError
from extods.feeder.model import PHASES

if TYPE_CHECKING:
    from extods.feeder.model import Feeder

#: MaxControlIter used for every solve: high enough for chains of regulators that move one tap at a time.
MAX_CONTROL_ITER = 1000

NodeVoltages = dict[tuple[str, str], float]

_lock = threading.Lock()
_engine: Any = None
T = TypeVar("T")


class DssSolveError(ExtodsError, RuntimeError):
    """OpenDSS could not compile or solve a model; the message is one line naming the file."""


def one_line(exc: BaseException) -> str:
    """An OpenDSS exception as a single line (the engine's messages carry the file and line on a 2nd line).

    The engine repeats some sentences once per failed attempt; repeats are dropped.
    """
    sentences: list[str] = []
    for sentence in " ".join(str(exc).split()).split(". "):
        if sentence not in sentences:
            sentences.append(sentence)
    return ". ".join(sentences)


@contextmanager
def dss_engine() -> Iterator[Any]:
    """The private OpenDSS engine, cleared, with the working directory left alone; holds the lock."""
    global _engine
    with _lock:
        if _engine is None:
            from opendssdirect import dss as global_dss

            _engine = global_dss.NewContext()
            _engine.Basic.AllowChangeDir(False)
        _engine.Text.Command("Clear")
        yield _engine


def dss_call(fail: Callable[[str], Exception], action: Callable[[], T]) -> T:
    """Run one engine call; an OpenDSS error becomes ``fail(one-line message)``."""
    from opendssdirect import dss as global_dss

    try:
        return action()
    except global_dss.DSSException as exc:
        raise fail(one_line(exc)) from None


def node_voltages_pu(dss: Any) -> NodeVoltages:
    """Voltage magnitude of every phase node (1, 2, 3 -> a, b, c) in pu of its bus's base voltage."""
    out: NodeVoltages = {}
    for node, v_pu in zip(dss.Circuit.AllNodeNames(), dss.Circuit.AllBusMagPu(), strict=True):
        bus, _, num = node.rpartition(".")
        if num in ("1", "2", "3"):
            out[(bus, PHASES[int(num) - 1])] = float(v_pu)
    return out


def solve_dss(master: str | Path, *, commands: Sequence[str] = ()) -> NodeVoltages:
    """Run ``master`` headless to its snapshot (dss_script), then ``commands`` (``"Open Line.sw7 1"``), solve.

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

        from extods.feeder.dss_script import run_snapshot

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
    from extods.feeder.dss_export import export_dss

    with tempfile.TemporaryDirectory(prefix="extods-dss-") as tmp:
        master = export_dss(feeder, Path(tmp), setpoints=setpoints)
        return solve_dss(master)
