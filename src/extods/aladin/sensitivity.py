"""The agent's side of ALADIN: how its proximal local solution moves with the broadcast.

The local step solves  min f(x) + lambda @ x[S] + rho/2 ||x[S] - tau||^2  over the area's constraints. With
c = rho tau - lambda its shared part y(c) = x*(c)[S] is piecewise affine in c; on the piece of the current
active set its Jacobian W = dy/dc is symmetric, positive semidefinite and at most 1/rho (a rho-strongly convex
proximal problem). W is what the area sends (n (n + 1) / 2 floats for n shared entries): the coordinator's
coupled QP needs nothing else of the area's internals. An entry the area's constraints pin has W = 0 there
(where a Schur complement of the area's Hessian would be infinite).

W comes from the KKT system of the active set: the equalities, the bounds that hold with a multiplier above
their slack, and the PV capability cones on their boundary (linearised, with their curvature mu / r (I - u u')
in the Hessian; without it an active cone would look flat). Quasi-definite regularisation keeps dependent
active rows (a bound on a variable the equalities already fix) solvable.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

#: regularisation of the KKT system: the Hessian's diagonal (flat directions) and the constraint block
HESSIAN_REG = 1e-9
CONSTRAINT_REG = 1e-10


@dataclass(frozen=True)
class ActiveCone:
    """A PV capability cone ||(p, q)|| <= s on its boundary: the positions of p and q, their values, the
    cone's multiplier ``mu`` (Clarabel's z0)."""

    ip: int
    iq: int
    p: float
    q: float
    mu: float
    stiffness: float = 0.0  # barrier form (no linearised row): mu / slack along the cone's normal


def proximal_sensitivity(
    *,
    hessian_diag: np.ndarray,
    a_eq: object,
    shared: np.ndarray,
    active_bounds: np.ndarray,
    cones: list[ActiveCone],
    cone_rows: bool = True,
) -> np.ndarray:
    """W = dx[S]/dc of the proximal solution (``hessian_diag``: the local QP's diagonal, rho included on
    the shared entries; ``active_bounds``: positions of variables held at a bound). Returns W (n_S x n_S)."""
    n = len(hessian_diag)
    h_rows, h_cols, h_vals = [np.arange(n)], [np.arange(n)], [np.asarray(hessian_diag, dtype=float) + HESSIAN_REG]
    c_rows, c_cols, c_vals = [], [], []
    row = 0
    for cone in cones:
        r = float(np.hypot(cone.p, cone.q))
        if r <= 1e-12:
            continue
        up, uq = cone.p / r, cone.q / r
        k = max(cone.mu, 0.0) / r
        h_rows.append(np.array([cone.ip, cone.iq, cone.ip, cone.iq]))
        h_cols.append(np.array([cone.ip, cone.iq, cone.iq, cone.ip]))
        h_vals.append(k * np.array([1 - up * up, 1 - uq * uq, -up * uq, -up * uq]))
        if not cone_rows:  # the barrier form: stiffness along the normal u instead of a row
            h_rows.append(np.array([cone.ip, cone.iq, cone.ip, cone.iq]))
            h_cols.append(np.array([cone.ip, cone.iq, cone.iq, cone.ip]))
            h_vals.append(cone.stiffness * np.array([up * up, uq * uq, up * uq, up * uq]))
            continue
        c_rows += [row, row]
        c_cols += [cone.ip, cone.iq]
        c_vals += [up, uq]
        row += 1
    hess = sp.csc_matrix((np.concatenate(h_vals), (np.concatenate(h_rows), np.concatenate(h_cols))), shape=(n, n))
    bounds = np.asarray(active_bounds, dtype=int)
    rows = [sp.csr_matrix(a_eq)]
    if len(bounds):
        rows.append(sp.csr_matrix((np.ones(len(bounds)), (np.arange(len(bounds)), bounds)), shape=(len(bounds), n)))
    if row:
        rows.append(sp.csr_matrix((c_vals, (c_rows, c_cols)), shape=(row, n)))
    cons = sp.vstack(rows, format="csc")
    m = cons.shape[0]
    kkt = sp.bmat([[hess, cons.T], [cons, -CONSTRAINT_REG * sp.identity(m)]], format="csc")
    shared = np.asarray(shared, dtype=int)
    rhs = np.zeros((n + m, len(shared)))
    rhs[shared, np.arange(len(shared))] = 1.0
    lu = spla.splu(kkt)
    sol = lu.solve(rhs)
    sol += lu.solve(rhs - kkt @ sol)  # one step of iterative refinement
    w = sol[shared, :]
    return 0.5 * (w + w.T)


def pack_symmetric(w: np.ndarray) -> np.ndarray:
    """The upper triangle of a symmetric matrix, row by row (n (n + 1) / 2 values): the wire form."""
    return np.asarray(w, dtype=float)[np.triu_indices(w.shape[0])]


def unpack_symmetric(packed: np.ndarray, n: int) -> np.ndarray:
    """The symmetric n x n matrix of ``pack_symmetric``; ValueError on a wrong length."""
    packed = np.asarray(packed, dtype=float)
    if packed.shape != (n * (n + 1) // 2,):
        raise ValueError(f"curvature has {packed.size} values, expected {n * (n + 1) // 2} for {n} shared entries")
    w = np.zeros((n, n))
    w[np.triu_indices(n)] = packed
    return w + np.triu(w, 1).T
