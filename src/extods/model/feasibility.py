"""Why an OPF case has no feasible point: the voltage limit that cannot be met, in one line.

The OPF's only constraints a case can break are its voltage band: the power flow itself always solves
and every PV unit may sit at zero. So when the centralized OPF is infeasible, the diagnosis relaxes the
band with one slack per node and bound (``v_min^2 - s_lo <= w <= v_max^2 + s_up``, s >= 0), keeps the
PV units' capabilities hard, and minimises the total slack: the node with the largest slack needs the
largest violation whatever the units do. Whether any unit can move that node at all comes from the
linear model's sensitivities (d w / d p and d w / d q of every PV phase, one sparse solve of the power
flow's equations): with none, the limit is out of every unit's reach (e.g. a regulated bus whose
voltage the regulator's fixed tap sets from the source).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from extods.feeder.model import Feeder
from extods.model.lindist import LinDistModel, LossTerms, Node, build_model
from extods.model.qp import QPData, VoltageLimits, opf_qp

# solver statuses that say "no feasible point" (cvxpy's names for the centralized OPF)
INFEASIBLE_STATUSES = frozenset({"infeasible", "infeasible_inaccurate"})

# a node's w moves by less than this (pu^2 per pu of power) for every PV phase: no unit in reach
SENSITIVITY_TOL = 1e-9


@dataclass(frozen=True)
class Infeasibility:
    """The binding voltage limit of an infeasible case (``side``: ``"above"`` v_max or ``"below"`` v_min)."""

    bus: str
    phase: str
    bus_kind: str  # "regulator bus" (the to-end of a regulator), "transformer bus" or "bus"
    v_pu: float  # the voltage the node needs at the least total violation
    limit_pu: float
    side: str
    units_in_reach: tuple[str, ...]  # PV units whose output moves this node

    @property
    def message(self) -> str:
        bound = "v_max" if self.side == "above" else "v_min"
        reach = ("no controllable unit in reach" if not self.units_in_reach
                 else f"{len(self.units_in_reach)} PV unit(s) in reach ({', '.join(self.units_in_reach[:3])}"
                      f"{', ...' if len(self.units_in_reach) > 3 else ''}) cannot hold it at their limits")
        return (f"{self.bus_kind} {self.bus} phase {self.phase} at {self.v_pu:.4g} pu {self.side} {bound} "
                f"{self.limit_pu:g}, {reach}")

    def as_dict(self) -> dict[str, object]:
        return {"bus": self.bus, "bus_kind": self.bus_kind, "phase": self.phase, "v_pu": self.v_pu,
                "limit_pu": self.limit_pu, "side": self.side, "units_in_reach": list(self.units_in_reach)}


def _elastic_slacks(qp: QPData, own: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """(w of the own nodes, slack above, slack below) at the least total violation; None if even that fails."""
    import cvxpy as cp  # server side only

    from extods.model.centralized import solve_clarabel

    x = cp.Variable(qp.n)
    s_up = cp.Variable(len(own), nonneg=True)
    s_lo = cp.Variable(len(own), nonneg=True)
    w = x[own]
    constraints = [qp.a_eq @ x == qp.b_eq, w <= qp.ub[own] + s_up, w >= qp.lb[own] - s_lo]
    other = np.setdiff1d(np.arange(qp.n), own)
    has_lb, has_ub = np.isfinite(qp.lb[other]), np.isfinite(qp.ub[other])
    if has_lb.any():
        constraints.append(x[other[has_lb]] >= qp.lb[other[has_lb]])
    if has_ub.any():
        constraints.append(x[other[has_ub]] <= qp.ub[other[has_ub]])
    if len(qp.soc_s):
        constraints.append(cp.SOC(qp.soc_s, cp.vstack([x[qp.soc_p], x[qp.soc_q]]), axis=0))
    # the total slack, plus a small quadratic so that the split of a shared violation is unique
    total = cp.sum(s_up + s_lo) + 1e-3 * (cp.sum_squares(s_up) + cp.sum_squares(s_lo))
    _, xv, _ = solve_clarabel(cp.Problem(cp.Minimize(total), constraints), x)
    if xv is None or s_up.value is None or s_lo.value is None:
        return None
    return xv[own], np.asarray(s_up.value), np.asarray(s_lo.value)


def units_in_reach(model: LinDistModel, node: Node) -> tuple[str, ...]:
    """The PV units whose active or reactive power moves the node's w in the linear model."""
    if not model.n_pv:
        return ()
    a = sp.csc_matrix(model.a_eq[: model.n_flow_rows])
    n_state = model.n_nodes + 2 * model.n_flows
    a_state, a_pv = a[:, :n_state], a[:, n_state:]
    if a_state.shape[0] != a_state.shape[1]:  # not a square power flow: every unit counts as in reach
        return tuple(dict.fromkeys(ph.pv for ph in model.pv_phases))
    # w = ... - A_state^-1 A_pv x_pv: the node's row of A_state^-1 is one transposed solve
    e = np.zeros(n_state)
    e[model.w_index(node)] = 1.0
    row = spla.spsolve(a_state.T.tocsc(), e)
    sens = np.abs(a_pv.T @ row)  # one entry per PV p, then q
    n = model.n_pv
    moving = [ph.pv for i, ph in enumerate(model.pv_phases)
              if max(sens[i], sens[n + i]) > SENSITIVITY_TOL]
    return tuple(dict.fromkeys(moving))


def bus_kind(feeder: Feeder, bus: str) -> str:
    """What feeds the bus, for the message: a regulator, a transformer, or a line (plain "bus")."""
    kinds = {b.kind for b in feeder.branches if b.closed and b.to_bus == bus}
    return "regulator bus" if "regulator" in kinds else "transformer bus" if "transformer" in kinds else "bus"


def diagnose(feeder: Feeder, limits: VoltageLimits, *, w_offset: Mapping[Node, float] | None = None,
             losses: LossTerms | str | None = "auto") -> Infeasibility | None:
    """The voltage limit the case cannot meet (None when the relaxed band needs no violation, i.e. the
    case is feasible as far as the voltages go, or the relaxed problem does not solve either).
    ``w_offset``, ``losses``: the model's AC offset correction and loss terms (``build_model``), as the
    period's OPF has them."""
    model = build_model(feeder, w_offset=w_offset, losses=losses)
    qp = opf_qp(model, limits)
    own = np.array([model.w_index(n) for n in model.objective_nodes], dtype=int)
    found = _elastic_slacks(qp, own)
    if found is None:
        return None
    w, s_up, s_lo = found
    worst_up, worst_lo = int(np.argmax(s_up)), int(np.argmax(s_lo))
    if max(s_up[worst_up], s_lo[worst_lo]) <= 1e-7:
        return None
    above = s_up[worst_up] >= s_lo[worst_lo]
    i = worst_up if above else worst_lo
    node = model.objective_nodes[i]
    return Infeasibility(
        bus=node[0], phase=node[1], bus_kind=bus_kind(feeder, node[0]), v_pu=float(np.sqrt(max(w[i], 0.0))),
        limit_pu=limits.v_max_pu if above else limits.v_min_pu, side="above" if above else "below",
        units_in_reach=units_in_reach(model, node),
    )
