"""The OpenDSS engine the package works in, and the small reads every element reader shares.

All work happens in one private OpenDSS engine (not the global ``opendssdirect.dss`` one, so callers'
own OpenDSS state is left alone), reused across calls because every engine instance costs memory that
is not given back. Calls are serialised by a lock. ``opendssdirect`` is imported on first use only: it
belongs to the server side (``extods[server]``).
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any, TypeVar

import numpy as np

from extods.feeder.model import PHASES

#: MaxControlIter used for every solve: high enough for chains of regulators that move one tap at a time.
MAX_CONTROL_ITER = 1000

NodeVoltages = dict[tuple[str, str], float]

_lock = threading.Lock()
_engine: Any = None
T = TypeVar("T")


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


def is_engine_error(exc: BaseException) -> bool:
    """True for an error the OpenDSS engine raised (``opendssdirect``'s DSSException)."""
    from opendssdirect import dss as global_dss

    return isinstance(exc, global_dss.DSSException)


def node_voltages_pu(dss: Any) -> NodeVoltages:
    """Voltage magnitude of every phase node (1, 2, 3 -> a, b, c) in pu of its bus's base voltage."""
    out: NodeVoltages = {}
    for node, v_pu in zip(dss.Circuit.AllNodeNames(), dss.Circuit.AllBusMagPu(), strict=True):
        bus, _, num = node.rpartition(".")
        if num in ("1", "2", "3"):
            out[(bus, PHASES[int(num) - 1])] = float(v_pu)
    return out


# --- reads of the active element ----------------------------------------------------------------------


def bus_of(spec: str) -> str:
    """The bus name of a terminal spec (``"650.1.2.3"`` -> ``"650"``), lower case as the engine keys it."""
    return spec.split(".", 1)[0].lower()


def terminals(dss: Any) -> list[list[int]]:
    """Node numbers of each terminal of the active element, conductor by conductor."""
    nodes = list(dss.CktElement.NodeOrder())
    nc = dss.CktElement.NumConductors()
    return [nodes[i : i + nc] for i in range(0, len(nodes), nc)]


def element_buses(dss: Any) -> list[str]:
    """The bus of each terminal of the active element."""
    return [bus_of(b) for b in dss.CktElement.BusNames()]


def yprim(dss: Any) -> np.ndarray:
    """The active element's primitive admittance matrix (siemens), one row per terminal conductor."""
    flat = np.asarray(dss.CktElement.YPrim(), dtype=float)
    y = flat[0::2] + 1j * flat[1::2]
    n = math.isqrt(y.size)
    return y.reshape(n, n)


def query(dss: Any, prop: str) -> str:
    """A property as the engine prints it (``? transformer.t1.%imag``): for properties the API lacks."""
    dss.Text.Command(f"? {prop}")
    return str(dss.Text.Result())


def any_terminal_open(dss: Any, n_terminals: int = 2) -> bool:
    """True if a terminal of the active element is open."""
    return any(dss.CktElement.IsOpen(t, 0) for t in range(1, n_terminals + 1))


# --- numbers as the feeder files hold them ------------------------------------------------------------


def sig(x: float) -> float:
    """Round to 10 significant digits, so regenerated feeder files do not differ in float noise."""
    return float(f"{x:.10g}")


def sig6(x: float) -> float:
    """Round to 6 significant digits (load-shape points: the committed files stay small)."""
    return float(f"{x:.6g}") + 0.0


def rounded_matrix(m: np.ndarray) -> list[list[float]]:
    """A real matrix as nested lists, each entry to 10 significant digits (no negative zeros)."""
    return [[sig(float(v)) + 0.0 for v in row] for row in m]
