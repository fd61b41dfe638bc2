"""Where LinDist3Flow stops being a power flow: documented thresholds, the checks, their one-line messages.

The model is linear around the nominal voltage, with the series losses of one operating point added as
constants (docs/model.md, "Validity"). Two things take it out of its range:

- a **voltage drop**: a node more than ``MAX_DROP_FRACTION`` (10 %) below nominal, i.e. below 0.90 pu (with
  the source at 1.0 pu: 10 % below its source). The model is linearised at w = 1 (constant-current loads,
  the nominal angles of the currents behind the loss terms), and the current of a constant-power load
  grows as 1/V, so its error grows quickly beyond that. Nominal, not the source, is the reference: a
  regulated feeder's source sits above 1.0 pu (IEEE 34: 1.05 pu, 0.93 pu behind its 4.16 kV
  transformer, where the model is within 0.004 pu of OpenDSS);
- **loss terms that do not settle**: the fixed point that finds them diverged (first-order terms are then
  kept) or was still moving by ``LOSS_SETTLED_PU`` (1e-6 pu) or more when its iterations ran out.

Beyond both, a negative ``w = |V|^2`` has no voltage at all: it is refused (``ModelRangeError``), never
clipped to zero.
"""

from __future__ import annotations

import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, TextIO

import numpy as np

from extods.errors import ExtodsError

if TYPE_CHECKING:
    from extods.model.lindist.layout import LinDistModel

#: a node more than this fraction below nominal is outside the model's range
MAX_DROP_FRACTION = 0.10
#: loss terms still contracting when the fixed point stops, by less than this (pu), have settled for any use
LOSS_SETTLED_PU = 1e-6


class ModelRangeError(ExtodsError, ValueError):
    """The linear model has no valid solution here (w < 0, or loss terms that never settle): the case is
    beyond what it can represent (one line; the commands exit 2)."""


def node_name(node: tuple[str, str]) -> str:
    return f"{node[0]}.{node[1]}"


def check_w_nonnegative(model: LinDistModel, w: np.ndarray) -> None:
    """Refuse a solution with ``w < 0`` at any node, naming the worst one."""
    if len(w) and float(np.min(w)) < 0.0:
        worst = int(np.argmin(w))
        count = int(np.sum(w < 0.0))
        others = f" (and {count - 1} other nodes)" if count > 1 else ""
        raise ModelRangeError(
            f"feeder {model.feeder.name!r}: LinDist3Flow gives w = |V|^2 = {float(w[worst]):.4g} pu^2 at node "
            f"{node_name(model.nodes[worst])}{others}: the voltage drop is beyond what the linear model can "
            "represent (docs/model.md, \"Validity\"); refused"
        )


@dataclass(frozen=True)
class LossStatus:
    """How the fixed point of the loss terms ended (``losses.solve_losses``)."""

    converged: bool  # the last change was below the tolerance
    fell_back: bool  # it diverged: the first-order terms (the losses of the lossless solution) are kept
    iterations: int
    last_change_pu: float  # the largest change of a loss term in the last iteration
    worst_flow: tuple[str, str] | None = None  # (branch, phase) of the largest loss term


def drop_warnings(feeder_name: str, source_v_pu: float, voltages: Mapping[tuple[str, str], float]) -> list[str]:
    """One line if any node is more than ``MAX_DROP_FRACTION`` below nominal, naming the lowest one and its
    drop from the source."""
    limit = 1.0 - MAX_DROP_FRACTION
    low = [(v, node) for node, v in voltages.items() if v < limit]
    if not low:
        return []
    v, node = min(low)
    others = f" (and {len(low) - 1} other nodes)" if len(low) > 1 else ""
    return [
        f"warning: feeder {feeder_name!r}: node {node_name(node)} is at {v:.3f} pu, {source_v_pu - v:.3f} pu below "
        f"its source ({source_v_pu:.3f} pu) and more than {MAX_DROP_FRACTION:.0%} below nominal{others}: beyond "
        "LinDist3Flow's range, its voltages there may be off by several percent (docs/model.md, \"Validity\")"
    ]


def loss_warnings(feeder_name: str, status: LossStatus | None, *, what: str = "base-case") -> list[str]:
    """One line if the loss terms' fixed point did not settle, naming the branch phase of the largest loss."""
    if status is None or status.converged or (not status.fell_back and status.last_change_pu < LOSS_SETTLED_PU):
        return []
    where = f" (largest at branch {status.worst_flow[0]} phase {status.worst_flow[1]})" if status.worst_flow else ""
    how = ("diverged, first-order terms kept" if status.fell_back
           else f"still moving by {status.last_change_pu:.2g} pu")
    return [
        f"warning: feeder {feeder_name!r}: the {what} loss terms did not settle after {status.iterations} "
        f"iterations ({how}){where}: beyond LinDist3Flow's range (docs/model.md, \"Validity\")"
    ]


def validity_warnings(model: LinDistModel, x: np.ndarray, status: LossStatus | None = None) -> list[str]:
    """Every warning for a whole-feeder solution ``x`` of ``model`` (loss terms, then the drop)."""
    name = model.feeder.name
    return [*loss_warnings(name, status), *drop_warnings(name, model.feeder.source.v_pu, model.voltages_pu(x))]


def print_warnings(lines: Sequence[str], stream: TextIO | None = None) -> None:
    """Print each warning on its own line (stderr by default)."""
    out = sys.stderr if stream is None else stream
    for line in lines:
        print(line, file=out)
