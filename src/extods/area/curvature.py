"""The agent's ALADIN answer: the gradient and condensed curvature of its last proximal solve.

Reads the prepared problem's last solution (x, Clarabel's slacks s and duals z, in the row order of
``extods.model.area.clarabel_data``: equalities, lower bounds, upper bounds, one 3-row cone per PV phase),
decides the active set and hands it to ``extods.aladin.sensitivity``. Only the condensed form leaves the
agent: W (packed upper triangle) and the gradient of the area's condensed objective at its shared values.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np

from extods.aladin.sensitivity import ActiveCone, pack_symmetric, proximal_sensitivity
from extods.model.area import AreaProblem

#: a bound or cone counts as active only when its slack is this small (relative to the bound): a point a few
#: 1e-6 inside a bound with a small multiplier is the interior point's answer on a degenerate bound, which
#: does not pin the solution (measured on IEEE 34's regulator nodes: counting it active made W 14 % wrong)
ACTIVE_SLACK = 1e-7


def _active(slack: np.ndarray, mult: np.ndarray) -> np.ndarray:
    return (mult > slack) & (slack <= ACTIVE_SLACK)


@dataclass(frozen=True)
class _ConicRows:
    """The last solve's slacks s and duals z cut into the row blocks of ``clarabel_data``: the lower and the
    upper bound rows (with the variables they bound) and one 3-row block per PV cone."""

    lower: np.ndarray
    s_lower: np.ndarray
    z_lower: np.ndarray
    upper: np.ndarray
    s_upper: np.ndarray
    z_upper: np.ndarray
    s_cone: np.ndarray  # (cones, 3)
    z_cone0: np.ndarray  # (cones,): each cone's first dual entry


def _conic_rows(problem: AreaProblem) -> _ConicRows:
    s, z = problem.last_s, problem.last_z
    assert s is not None and z is not None
    o = problem.base_qp.a_eq.shape[0]
    lower, upper = problem.lower_bounded, problem.upper_bounded
    nl, nu = len(lower), len(upper)
    o2 = o + nl + nu
    n_cones = len(problem.base_qp.soc_s)
    return _ConicRows(lower=lower, s_lower=s[o:o + nl], z_lower=z[o:o + nl],
                      upper=upper, s_upper=s[o + nl:o2], z_upper=z[o + nl:o2],
                      s_cone=np.reshape(s[o2:o2 + 3 * n_cones], (n_cones, 3)),
                      z_cone0=z[o2:o2 + 3 * n_cones:3])


def active_set(problem: AreaProblem) -> tuple[np.ndarray, list[ActiveCone]]:
    """(variables held at a bound, PV cones on their boundary) of the last solve: a bound row or cone is
    active when its multiplier exceeds its slack and the slack is at most ``ACTIVE_SLACK``."""
    rows, qp = _conic_rows(problem), problem.base_qp
    act_l = rows.lower[_active(rows.s_lower, rows.z_lower)]
    act_u = rows.upper[_active(rows.s_upper, rows.z_upper)]
    cones = []
    for j, ((s0, s1, s2), z0) in enumerate(zip(rows.s_cone, rows.z_cone0, strict=True)):
        r = float(np.hypot(s1, s2))
        if z0 > s0 - r and s0 - r <= ACTIVE_SLACK * max(1.0, s0) and r > 1e-12:
            cones.append(ActiveCone(int(qp.soc_p[j]), int(qp.soc_q[j]), float(s1), float(s2), float(z0)))
    return np.union1d(act_l, act_u).astype(int), cones


def active_set_digest(bounds: np.ndarray, cones: list[ActiveCone]) -> int:
    """A 64-bit digest of the active set (the bound positions and cone positions): equal digests of two
    answers mean the same active set, so the coordinator can tell a settled area without seeing its internals."""
    h = hashlib.blake2b(digest_size=8)
    h.update(np.asarray(bounds, dtype="<i8").tobytes())
    h.update(b"|")
    h.update(np.asarray([c.ip for c in cones], dtype="<i8").tobytes())
    return int.from_bytes(h.digest(), "little")


def barrier_terms(problem: AreaProblem) -> tuple[np.ndarray, list[ActiveCone]]:
    """The interior point's own view of the inequalities at its last iterate: per variable the barrier
    stiffness sum of z / s of its bound rows, and every PV cone with its multiplier and slack.

    Clarabel stops with complementarity s z of about 1e-7 (a bound held with s = 5e-7, z = 0.04; a degenerate
    one at s = 5e-6 with a small z): a yes/no active set read off such a point is wrong either way on some
    rows (measured on IEEE 34: 14 % and 60 % errors in W against finite differences), while z / s weighs
    each row as the interior point's Newton step does."""
    rows, qp = _conic_rows(problem), problem.base_qp
    stiff = np.zeros(qp.n)
    np.add.at(stiff, rows.lower, _ratio(rows.z_lower, rows.s_lower))
    np.add.at(stiff, rows.upper, _ratio(rows.z_upper, rows.s_upper))
    cones = []
    for j, ((s0, s1, s2), z0) in enumerate(zip(rows.s_cone, rows.z_cone0, strict=True)):
        z0 = float(z0)
        r = float(np.hypot(s1, s2))
        if r > 1e-12 and z0 > 0:
            cones.append(ActiveCone(int(qp.soc_p[j]), int(qp.soc_q[j]), float(s1), float(s2), z0,
                                    stiffness=float(_ratio(np.array([z0]), np.array([max(s0 - r, 0.0)]))[0])))
    return stiff, cones


#: the largest barrier stiffness z / s, pu (a bound with s = 0 would pin its variable): a bound that pins a
#: shared entry on the linearisation is in truth one-sided, and two areas pinning the same entry at different
#: values make the coupled QP inconsistent (IEEE 34 in 3 areas: slack 1e-2 pu, duals 1e8, no convergence
#: with a cap of 1e10; 15 rounds with 1e4, 18 with 1e3; IEEE 34 in 5 areas: none in 80 with 1e4 or 1e5, 42
#: with 1e3; IEEE 123 in 20 areas 21 with 1e4, 25 with 1e3): the smaller cap converges on every case measured
MAX_STIFFNESS = 1e3


def _ratio(z: np.ndarray, s: np.ndarray) -> np.ndarray:
    return np.minimum(np.maximum(z, 0.0) / np.maximum(s, z / MAX_STIFFNESS + 1e-300), MAX_STIFFNESS)


def condensed_answer(problem: AreaProblem, tau: np.ndarray, lam: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """(gradient, packed curvature, active-set digest) of the last solve, which answered ``tau`` and ``lam``.

    gradient: of the area's condensed objective F(s) = min {f(x) : x[S] = s, x feasible} at s = gamma, which
    the proximal step's optimality gives as rho (tau - gamma) - lambda. curvature: W = d gamma / d(rho tau -
    lambda), packed (``extods.aladin.sensitivity.pack_symmetric``).
    """
    assert problem.last_x is not None
    shared = problem.shared_index
    gamma = problem.last_x[shared]
    rho = problem.rho_entry
    gradient = rho * (np.asarray(tau, dtype=float) - gamma) - np.asarray(lam, dtype=float)
    hess = problem.base_qp.p_diag.copy()
    np.add.at(hess, shared, rho)
    stiff, barrier_cones = barrier_terms(problem)
    w = proximal_sensitivity(hessian_diag=hess + stiff, a_eq=problem.base_qp.a_eq, shared=shared,
                             active_bounds=np.zeros(0, dtype=int), cones=barrier_cones, cone_rows=False)
    bounds, cones = active_set(problem)
    return gradient, pack_symmetric(w), active_set_digest(bounds, cones)
