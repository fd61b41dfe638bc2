"""The series losses LinDist3Flow adds as constants: evaluated at a solution, found by a fixed point.

LinDist3Flow without losses puts every voltage too high on long or heavily loaded feeders. The losses of
one operating point (the base case: every PV unit at its available power, unity power factor) are added
as constants (docs/model.md, "Losses"): a loss on the sending-end flow of each branch phase, and
``|dV|^2`` in its voltage drop. ``solve_losses`` finds them on a model built without them; the caller
keeps the result (the prepared case computes it once per feeder and passes it to every model it builds).
"""

from __future__ import annotations

import cmath
import itertools
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from extods.feeder.model import PHASE_INDEX
from extods.model.lindist.layout import LinDistModel, pv_vector
from extods.model.lindist.terms import (
    LossTerms,
    Node,
    Nominal,
    coupling_terms,
    impedance_pu,
    mutual_pu,
    nominal_phasors,
)
from extods.model.lindist.validity import LossStatus


@dataclass(frozen=True)
class LossSolution:
    """Loss terms and how the fixed point that found them ended."""

    terms: LossTerms
    status: LossStatus


class LossEvaluator:
    """Series losses ``dV conj(I)`` and ``|dV|^2`` of every (branch, phase) of a whole-feeder model, vectorised.

    ``I_s = conj(S_s / V_s)`` with the sending-end flow S_s of the branch phase (for a coupled transformer:
    on its to side, behind the ideal coupling) and ``V_s`` the sending voltage ahead of the impedance:
    ``|V_s|^2 = t^2 w_from`` (``sum_k alpha[s, k] w_k`` for a coupled transformer) at the nominal angle of
    the to-end node; ``dV = Z I`` with Z in pu of the to-bus base (switches: zero).
    """

    def __init__(self, model: LinDistModel, nominal: Nominal | None = None) -> None:
        phasors, shifts = nominal_phasors(model.feeder) if nominal is None else nominal
        self.angle, self.send = self._sending(model, phasors, shifts)
        self.z = self._impedances(model)
        self.n_nodes = model.n_nodes
        self.n_flows = model.n_flows

    @staticmethod
    def _sending(
        model: LinDistModel, phasors: Mapping[Node, complex], shifts: Mapping[str, complex]
    ) -> tuple[np.ndarray, sp.csr_matrix]:
        """The nominal angle of each flow's to-end node, and the matrix giving ``|V_s|^2`` from w."""
        by_name = {b.name: b for b in model.feeder.branches}
        angles = {node: cmath.phase(v) for node, v in phasors.items()}
        n = model.n_flows
        angle = np.empty(n, dtype=complex)
        s_rows: list[int] = []
        s_cols: list[int] = []
        s_vals: list[float] = []
        coupled: dict[str, np.ndarray] = {}
        for f, (name, phase) in enumerate(model.flows):
            br = by_name[name]
            angle[f] = np.exp(1j * angles[(br.to_bus, phase)])
            if br.coupling is None:
                s_rows.append(f)
                s_cols.append(model.node_index[(br.from_bus, phase)])
                s_vals.append((br.taps or {}).get(phase, 1.0) ** 2)
            else:
                if name not in coupled:
                    coupled[name] = coupling_terms(br, phasors, shifts.get(name, 0j))[0]
                row = br.phases.index(phase)
                for c, k in enumerate(br.phases_from()):
                    s_rows.append(f)
                    s_cols.append(model.node_index[(br.from_bus, k)])
                    s_vals.append(float(coupled[name][row, c]))
        return angle, sp.csr_matrix((s_vals, (s_rows, s_cols)), shape=(n, model.n_nodes))

    @staticmethod
    def _impedances(model: LinDistModel) -> sp.csr_matrix:
        """The series impedance between flows (pu), a three-winding twin's mutual part included."""
        feeder = model.feeder
        by_name = {b.name: b for b in feeder.branches}
        rows: list[int] = []
        cols: list[int] = []
        vals: list[complex] = []
        first: dict[str, int] = {}
        for f, (name, _) in enumerate(model.flows):
            first.setdefault(name, f)
        for name, f0 in first.items():
            br = by_name[name]
            if br.kind == "switch":
                continue
            idx = [PHASE_INDEX[p] for p in br.phases]
            blocks = [(f0, impedance_pu(feeder, br)[np.ix_(idx, idx)])]
            if br.mutual is not None and br.mutual.branch in first:  # a three-winding twin's current too
                blocks.append((first[br.mutual.branch], mutual_pu(feeder, br, by_name[br.mutual.branch])))
            for t0, z in blocks:
                for i in range(z.shape[0]):
                    for j in range(z.shape[1]):
                        if z[i, j] != 0:
                            rows.append(f0 + i)
                            cols.append(t0 + j)
                            vals.append(z[i, j])
        n = model.n_flows
        return sp.csr_matrix((vals, (rows, cols)), shape=(n, n), dtype=complex)

    def __call__(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        n0, n = self.n_nodes, self.n_flows
        s = x[n0 : n0 + n] + 1j * x[n0 + n : n0 + 2 * n]
        v = np.sqrt(np.maximum(self.send @ x[: self.n_nodes], 1e-6)) * self.angle
        i = np.conj(s / v)
        dv = self.z @ i
        return dv * np.conj(i), np.abs(dv) ** 2


def loss_rows(model: LinDistModel) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per flow: its P balance row, Q balance row and drop row (-1 where the model has none)."""
    flows = model.flows
    p_rows = np.array([model.balance_rows.get(f, (-1, -1))[0] for f in flows], dtype=int)
    q_rows = np.array([model.balance_rows.get(f, (-1, -1))[1] for f in flows], dtype=int)
    d_rows = np.array([model.drop_rows.get(f, -1) for f in flows], dtype=int)
    return p_rows, q_rows, d_rows


def apply_losses(model: LinDistModel, terms: LossTerms) -> None:
    """Add loss terms to the right-hand side of a model built without them."""
    p_rows, q_rows, d_rows = loss_rows(model)
    for i, f in enumerate(model.flows):
        loss, drop = terms.get(f, (0j, 0.0))
        if p_rows[i] >= 0:
            model.b_eq[p_rows[i]] += loss.real
            model.b_eq[q_rows[i]] += loss.imag
        if d_rows[i] >= 0:
            model.b_eq[d_rows[i]] += drop


def state_solver(model: LinDistModel) -> tuple[spla.SuperLU, sp.csc_matrix, int]:
    """The factorised power flow of a whole-feeder model (PV outputs fixed), its PV columns, the state size."""
    n_state = model.n_nodes + 2 * model.n_flows
    a = model.a_eq.tocsr()[: model.n_flow_rows].tocsc()
    a_state = a[:, :n_state]
    if a_state.shape[0] != a_state.shape[1]:
        raise ValueError(f"feeder {model.feeder.name!r}: loss terms need the whole feeder (a square power flow)")
    return spla.splu(a_state.tocsc()), a[:, n_state:], n_state


def solve_losses(
    model: LinDistModel,
    *,
    iterations: int = 30,
    tol: float = 1e-10,
    nominal: Nominal | None = None,
    x_pv: np.ndarray | None = None,
    fall_back: bool = True,
) -> LossSolution:
    """The loss terms of a whole-feeder model built without losses, by fixed point at its own solution.

    ``x_pv``: an x holding the PV outputs to solve at (default: the base case, every unit at its available
    power, unity pf). The matrix is factorised once; each iteration only changes the right-hand side.
    Converged, or still contracting when the iterations ran out (slow on heavily loaded open-delta banks):
    the last iterate. A fixed point that diverges keeps the first-order terms (the losses of the lossless
    solution) when ``fall_back``, else its last iterate (docs/model.md). ``nominal``: the feeder's
    ``nominal_phasors`` when the caller has them already.
    """
    x0 = pv_vector(model, None, use_pv=True) if x_pv is None else x_pv
    lu, a_pv, n_state = state_solver(model)
    b0 = model.b_eq[: model.n_flow_rows] - a_pv @ x0[n_state:]
    p_rows, q_rows, d_rows = loss_rows(model)
    has_bal, has_drop = p_rows >= 0, d_rows >= 0
    evaluate = LossEvaluator(model, nominal)
    loss = np.zeros(model.n_flows, dtype=complex)
    drop = np.zeros(model.n_flows)
    x = x0.copy()
    first: tuple[np.ndarray, np.ndarray] | None = None
    changes: list[float] = []
    with np.errstate(all="ignore"):
        for _ in range(iterations):
            b = b0.copy()
            b[p_rows[has_bal]] += loss.real[has_bal]
            b[q_rows[has_bal]] += loss.imag[has_bal]
            b[d_rows[has_drop]] += drop[has_drop]
            x[:n_state] = lu.solve(b)
            new_loss, drop = evaluate(x)
            if first is None:
                first = (new_loss, drop)
            changes.append(float(np.max(np.abs(new_loss - loss), initial=0.0)))
            loss = new_loss
            if not np.isfinite(changes[-1]) or changes[-1] < tol:
                break
    tail = changes[-4:]
    contracting = all(np.isfinite(tail)) and all(b <= a for a, b in itertools.pairwise(tail))
    converged = bool(changes) and changes[-1] < tol
    fell_back = first is not None and not (converged or contracting) and fall_back
    if fell_back:
        loss, drop = first  # type: ignore[misc]
    worst = int(np.nanargmax(np.abs(loss))) if len(loss) and np.isfinite(np.abs(loss)).any() else None
    status = LossStatus(converged=converged, fell_back=fell_back, iterations=len(changes),
                        last_change_pu=changes[-1] if changes else 0.0,
                        worst_flow=model.flows[worst] if worst is not None else None)
    return LossSolution({f: (complex(loss[i]), float(drop[i])) for i, f in enumerate(model.flows)}, status)
