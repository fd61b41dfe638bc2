"""The local ADMM subproblem of one area, built once and re-solved with new tau and lambda.

    min  f_A(x) + lambda @ gamma + (rho / 2) ||gamma - tau||^2     (gamma = x[shared])

The constant lambda @ tau is dropped. Only the linear term q = q_0 + lambda - rho tau changes from
one iteration to the next, so the problem goes to Clarabel once and every re-solve is a data update
(``solver.update(q=...)``), which needs presolve and structural-zero dropping off. When the
coordinator sends a per-entry rho that differs from the current one, the diagonal of P changes too
(``solver.update(P=...)`` with the same sparsity: Clarabel refactors its KKT matrix at every interior
point iteration anyway, so this costs no extra factorisation and keeps the symbolic one).

A new operating period (``extods operate``) changes only the data of the constraints: the loads (and
the loss and AC-correction constants) in b_eq, the PV availability in the upper bounds of p (and, with
an objective that prices curtailment, in the b_eq rows ``p + curtail = p_avail``, extods.model.qp). That is
``update_data``: the same solver object gets the new right-hand side (``solver.update(b=...)``).

This module is on the agent's import path: numpy, scipy, clarabel and pydantic only (no cvxpy).
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace

import clarabel
import numpy as np
import scipy.sparse as sp

from extods.feeder.model import Feeder
from extods.model.lindist import LinDistModel, LossTerms, Node, build_model
from extods.model.objective import Objective
from extods.model.qp import QPData, VoltageLimits, opf_qp, setpoints_of
from extods.solver import SOLVED_STATUSES

SharedKeyTuple = tuple[str, str, str, str]  # (quantity "w" | "P" | "Q", branch, bus, phase)

#: a "solved" point whose PV phases leave their capability by more than this fraction of the rating is not
#: trusted: far above Clarabel's own error on a sound problem (about 1e-8), reached when a diverging run's
#: tau and lambda grow huge (measured: 6 % over the rating at lambda ~1e3 on IEEE 123's locked-out area)
CAPABILITY_SLACK_REL = 1e-3


@dataclass(frozen=True)
class LocalSolution:
    """What one local solve gives the coordinator."""

    gamma: np.ndarray
    objective: float  # f_A alone, without the ADMM terms
    status: str  # "Solved", "AlmostSolved", or the solver's failure status
    solve_time_s: float

    @property
    def ok(self) -> bool:
        return self.status in SOLVED_STATUSES


def as_key_tuple(key: object) -> SharedKeyTuple:
    """Accept a partition SharedKey (attributes) or a plain 4-tuple."""
    if isinstance(key, tuple | list):
        q, b, bus, ph = key
        return (str(q), str(b), str(bus), str(ph))
    return (key.quantity, key.branch, key.bus, key.phase)  # type: ignore[attr-defined]


def shared_local_index(model: LinDistModel, keys: Sequence[object]) -> np.ndarray:
    """Positions in the model's x of the shared entries, in the order of ``keys``."""
    out = []
    for key in keys:
        quantity, branch, bus, phase = as_key_tuple(key)
        if quantity == "w":
            out.append(model.w_index((bus, phase)))
        elif quantity == "P":
            out.append(model.p_index(branch, phase))
        elif quantity == "Q":
            out.append(model.q_index(branch, phase))
        else:
            raise ValueError(f"shared key {key!r}: quantity must be w, P or Q")
    return np.asarray(out, dtype=int)


def clarabel_data(qp: QPData) -> tuple[sp.csc_matrix, sp.csc_matrix, np.ndarray, list[object]]:
    """P, A, b and cones of the QP in Clarabel's form A x + s = b, s in K."""
    n = qp.n
    p_mat = sp.diags(qp.p_diag, format="csc")
    blocks = [sp.csr_matrix(qp.a_eq)]
    rhs = [qp.b_eq]
    cones: list[object] = [clarabel.ZeroConeT(qp.a_eq.shape[0])]
    eye = sp.identity(n, format="csr")
    has_lb = np.flatnonzero(np.isfinite(qp.lb))
    has_ub = np.flatnonzero(np.isfinite(qp.ub))
    blocks += [-eye[has_lb], eye[has_ub]]
    rhs += [-qp.lb[has_lb], qp.ub[has_ub]]
    cones.append(clarabel.NonnegativeConeT(len(has_lb) + len(has_ub)))
    m = len(qp.soc_s)
    if m:
        rows = np.concatenate([3 * np.arange(m) + 1, 3 * np.arange(m) + 2])
        cols = np.concatenate([qp.soc_p, qp.soc_q])
        blocks.append(sp.csr_matrix((-np.ones(2 * m), (rows, cols)), shape=(3 * m, n)))
        soc_b = np.zeros(3 * m)
        soc_b[0::3] = qp.soc_s
        rhs.append(soc_b)
        cones += [clarabel.SecondOrderConeT(3) for _ in range(m)]
    a_mat = sp.vstack(blocks, format="csc")
    return p_mat, a_mat, np.concatenate(rhs), cones


def clarabel_rhs(qp: QPData, has_lb: np.ndarray, has_ub: np.ndarray) -> np.ndarray:
    """The b of ``clarabel_data`` for new b_eq, lb and ub with the same finite bounds (``has_lb``, ``has_ub``)."""
    m = len(qp.soc_s)
    soc_b = np.zeros(3 * m)
    soc_b[0::3] = qp.soc_s
    return np.concatenate([qp.b_eq, -qp.lb[has_lb], qp.ub[has_ub], soc_b])


def clarabel_settings(*, refine: bool = False) -> clarabel.DefaultSettings:
    """Settings that allow data updates. Without iterative refinement of the KKT solves a re-solve takes
    about 40 % less time (measured on IEEE 123's largest area, gamma within 1e-7); ``refine=True`` is the
    fallback for a solve that fails without it."""
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    settings.presolve_enable = False  # data updates are refused when presolve changed the problem
    settings.input_sparse_dropzeros = False  # ... or when structural zeros were dropped
    settings.iterative_refinement_enable = refine
    # (the default tolerances stay: at 1e-7 some tie flows, weakly determined, moved by ~1e-4, ADMM's epsilon)
    return settings


class AreaProblem:
    """One area's prepared QP; ``solve(tau, lam)`` re-solves it with new consensus data."""

    def __init__(
        self,
        feeder: Feeder,
        *,
        buses: Sequence[str],
        ghost_ties: Sequence[str],
        root_tie: str | None,
        shared_keys: Sequence[object],
        rho: float,
        limits: VoltageLimits | None = None,
        losses: LossTerms | str | None = "auto",
        nominal: tuple[Mapping[Node, complex], Mapping[str, complex]] | None = None,
        pv_order: Sequence[tuple[str, str]] | None = None,
        objective: Objective | None = None,
    ) -> None:
        self.model = build_model(
            feeder, buses=buses, ghost_ties=ghost_ties, root_tie=root_tie, losses=losses, nominal=nominal
        )
        own = [(ph.pv, ph.phase) for ph in self.model.pv_phases]
        if pv_order is not None and own != [tuple(x) for x in pv_order]:  # by name, not by count
            raise ValueError(f"the configuration pins the PV phases {list(map(list, pv_order))} but the area model "
                             f"has {list(map(list, own))}")
        self.base_qp = opf_qp(self.model, limits or VoltageLimits(), objective)
        self.shared_index = shared_local_index(self.model, shared_keys)
        self.n_shared = len(self.shared_index)
        # the penalty of each shared entry: the configuration's (its scalar on every entry), and the one now
        self.rho_config = np.full(self.n_shared, float(rho))
        self.rho_entry = self.rho_config.copy()
        self._q0 = self.base_qp.q.copy()
        qp = self.admm_qp(np.zeros(self.n_shared), np.zeros(self.n_shared))
        self._data = clarabel_data(qp)
        p_mat, a_mat, b_vec, cones = self._data
        self._solver = clarabel.DefaultSolver(p_mat, qp.q, a_mat, b_vec, cones, clarabel_settings())
        self._careful: clarabel.DefaultSolver | None = None  # with iterative refinement, built on first need
        self.fallbacks = 0
        self.rho_updates = 0
        self.data_updates = 0
        self._has_lb = np.flatnonzero(np.isfinite(self.base_qp.lb))
        self._has_ub = np.flatnonzero(np.isfinite(self.base_qp.ub))
        self.last_x: np.ndarray | None = None
        self.last_s: np.ndarray | None = None  # Clarabel's slacks and duals of the last solve (ALADIN's active set)
        self.last_z: np.ndarray | None = None

    @property
    def lower_bounded(self) -> np.ndarray:
        """Positions of the variables with a finite lower bound (the order of their rows in Clarabel's A)."""
        return self._has_lb.copy()

    @property
    def upper_bounded(self) -> np.ndarray:
        """Positions of the variables with a finite upper bound (rows after the lower bounds')."""
        return self._has_ub.copy()

    def admm_qp(self, tau: np.ndarray, lam: np.ndarray) -> QPData:
        """The full local QP for given tau and lambda (constant lambda @ tau dropped)."""
        qp = self.base_qp
        p_diag = qp.p_diag.copy()
        np.add.at(p_diag, self.shared_index, self.rho_entry)
        return replace(qp, p_diag=p_diag, q=self._linear_term(tau, lam),
                       const=qp.const + 0.5 * float(self.rho_entry @ (tau * tau)))

    def _linear_term(self, tau: np.ndarray, lam: np.ndarray) -> np.ndarray:
        q = self._q0.copy()
        np.add.at(q, self.shared_index, np.asarray(lam, dtype=float) - self.rho_entry * np.asarray(tau, dtype=float))
        return q

    def _set_rho(self, rho: np.ndarray) -> None:
        """New per-entry penalties: P's diagonal changes in place (same sparsity), no rebuild."""
        self.rho_entry = rho.copy()
        p_new = sp.diags(self.admm_qp(np.zeros(self.n_shared), np.zeros(self.n_shared)).p_diag, format="csc")
        p_old = self._data[0]
        if p_new.nnz != p_old.nnz or not np.array_equal(p_new.indices, p_old.indices):
            raise ValueError("rho change altered the sparsity of P")
        self._data = (p_new, *self._data[1:])
        self._solver.update(P=p_new.data)
        if self._careful is not None:
            self._careful.update(P=p_new.data)
        self.rho_updates += 1

    def update_data(self, *, b_eq: np.ndarray | None = None, lb: np.ndarray | None = None,
                    ub: np.ndarray | None = None) -> None:
        """New constraint data of the same problem (a new period's loads in ``b_eq``, PV availability in
        ``ub``): the prepared solver is updated in place (``solver.update(b=...)``), never rebuilt.

        Every array has the full length (b_eq: rows of A_eq; lb, ub: variables); a bound may change its
        value but not whether it is finite (that would change the constraint rows). ValueError, and no
        change at all, on a wrong shape, a NaN, a finite bound turning infinite or the reverse, or lb > ub.
        """
        qp = self.base_qp
        new_b = qp.b_eq if b_eq is None else np.array(b_eq, dtype=float)
        new_lb = qp.lb if lb is None else np.array(lb, dtype=float)
        new_ub = qp.ub if ub is None else np.array(ub, dtype=float)
        if new_b.shape != qp.b_eq.shape or new_lb.shape != qp.lb.shape or new_ub.shape != qp.ub.shape:
            raise ValueError(f"data update of the wrong size: b_eq {new_b.shape} (expected {qp.b_eq.shape}), "
                             f"lb {new_lb.shape}, ub {new_ub.shape} (expected {qp.lb.shape})")
        if not np.all(np.isfinite(new_b)) or np.isnan(new_lb).any() or np.isnan(new_ub).any():
            raise ValueError("data update with NaN or infinite b_eq values")
        if not (np.array_equal(np.flatnonzero(np.isfinite(new_lb)), self._has_lb)
                and np.array_equal(np.flatnonzero(np.isfinite(new_ub)), self._has_ub)):
            raise ValueError("data update turns a finite bound infinite or the reverse (the constraints would change)")
        if np.any(new_lb > new_ub):
            first = int(np.flatnonzero(new_lb > new_ub)[0])
            raise ValueError(f"data update: lb > ub at variable {first}")
        self.base_qp = replace(qp, b_eq=new_b, lb=new_lb, ub=new_ub)
        b_vec = clarabel_rhs(self.base_qp, self._has_lb, self._has_ub)
        p_mat, a_mat, _old, cones = self._data
        self._data = (p_mat, a_mat, b_vec, cones)
        self._solver.update(b=b_vec)
        if self._careful is not None:
            self._careful.update(b=b_vec)
        self.data_updates += 1
        self.last_x = None  # the last solution belongs to the old data

    def solve(self, tau: np.ndarray, lam: np.ndarray, rho: np.ndarray | None = None) -> LocalSolution:
        """Re-solve with new tau and lambda, and per-entry rho (None: the configuration's scalar rho); a failed
        solve is reported in ``status``, never raised."""
        tau = np.asarray(tau, dtype=float)
        lam = np.asarray(lam, dtype=float)
        bad_rho = rho is not None and (np.shape(rho) != (self.n_shared,) or not np.all(np.asarray(rho) > 0))
        if tau.shape != (self.n_shared,) or lam.shape != (self.n_shared,) or bad_rho:
            return LocalSolution(np.full(self.n_shared, np.nan), float("nan"), "BadInput", 0.0)
        start = time.perf_counter()
        try:
            target = self.rho_config if rho is None else np.asarray(rho, dtype=float)
            if not np.array_equal(target, self.rho_entry):  # no rho given: the configuration's
                self._set_rho(target)
            q = self._linear_term(tau, lam)
            self._solver.update(q=q)
            sol = self._solver.solve()
            status = self._trusted_status(sol)
            if status not in SOLVED_STATUSES:  # try once more, with iterative refinement
                self.fallbacks += 1
                if self._careful is None:
                    p_mat, a_mat, b_vec, cones = self._data
                    self._careful = clarabel.DefaultSolver(p_mat, q, a_mat, b_vec, cones,
                                                           clarabel_settings(refine=True))
                else:
                    self._careful.update(q=q)
                sol = self._careful.solve()
                status = self._trusted_status(sol)
            x = np.asarray(sol.x)
        except Exception as exc:  # the solver's own failure must not escape into the protocol
            return LocalSolution(
                np.full(self.n_shared, np.nan), float("nan"), f"SolverError: {exc}", time.perf_counter() - start
            )
        elapsed = time.perf_counter() - start
        if status not in SOLVED_STATUSES:
            return LocalSolution(np.full(self.n_shared, np.nan), float("nan"), status, elapsed)
        self.last_x = x
        self.last_s, self.last_z = np.asarray(sol.s), np.asarray(sol.z)
        return LocalSolution(x[self.shared_index].copy(), self.base_qp.objective(x), status, elapsed)

    def _trusted_status(self, sol: object) -> str:
        """The solver's status, or "Inaccurate" for a point it calls solved that leaves the PV capability."""
        status = str(sol.status)  # type: ignore[attr-defined]
        if status in SOLVED_STATUSES and self.capability_excess(np.asarray(sol.x)) > CAPABILITY_SLACK_REL:  # type: ignore[attr-defined]
            return "Inaccurate"  # not sent as solved
        return status

    def capability_excess(self, x: np.ndarray) -> float:
        """How far a point's PV phases leave their capability (0 <= p <= p_avail, |p + jq| <= s), as the
        largest excess over a phase's rating; 0 inside (an agent checks its own answer before sending it,
        so that a solver's inaccuracy is reported as a failed solve, not as an implausible update)."""
        qp = self.base_qp
        if not len(qp.soc_s):
            return 0.0
        p, q, s = x[qp.soc_p], x[qp.soc_q], qp.soc_s
        excess = np.maximum.reduce([np.hypot(p, q) - s, -p, p - qp.ub[qp.soc_p]])
        return float(np.max(np.maximum(excess, 0.0) / np.maximum(s, 1e-12)))

    def setpoints(self) -> list[tuple[str, str, str, float, float]]:
        """PV setpoints (pv, bus, phase, p_kw, q_kvar) of the last successful solve."""
        if self.last_x is None:
            return []
        return setpoints_of(self.model, self.last_x)

    def voltages_pu(self) -> dict[tuple[str, str], float]:
        if self.last_x is None:
            return {}
        v = self.model.voltages_pu(self.last_x)
        return {n: v[n] for n in self.model.objective_nodes}
