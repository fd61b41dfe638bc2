"""Consensus ADMM arithmetic as pure functions (DESIGN.md section 2).

Each area A holds the shared entries ``index[A]`` (positions in the global vector tau). Its local
copy is gamma_A, its dual lambda_A. Per iteration, after the local solves:

    tau_i      = mean over the areas sharing i of (gamma_A,i + lambda_A,i / rho)
    lambda_A  += rho (gamma_A - tau[index_A])
    primal     = max |gamma_A,i - tau_i|,   dual = max |tau_i(k) - tau_i(k-1)|

An area whose update missed the deadline contributes the newest gamma the coordinator holds.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Residuals:
    primal: float
    dual: float

    def converged(self, epsilon: float) -> bool:
        return self.primal < epsilon and self.dual < epsilon


def global_update(
    gammas: Mapping[int, np.ndarray],
    lams: Mapping[int, np.ndarray],
    index: Mapping[int, np.ndarray],
    n_global: int,
    rho: float,
) -> np.ndarray:
    """The new global values tau from every area's newest gamma and its dual."""
    total = np.zeros(n_global)
    count = np.zeros(n_global)
    for area, idx in index.items():
        np.add.at(total, idx, gammas[area] + lams[area] / rho)
        np.add.at(count, idx, 1.0)
    if np.any(count == 0):
        missing = np.flatnonzero(count == 0)[:5].tolist()
        raise ValueError(f"global entries {missing} are held by no area")
    return total / count


def dual_update(lam: np.ndarray, gamma: np.ndarray, tau_local: np.ndarray, rho: float) -> np.ndarray:
    """lambda + rho (gamma - tau) for one area (``tau_local`` = tau at the area's entries)."""
    return lam + rho * (gamma - tau_local)


def residuals(
    gammas: Mapping[int, np.ndarray],
    index: Mapping[int, np.ndarray],
    tau: np.ndarray,
    tau_prev: np.ndarray,
) -> Residuals:
    """Primal and dual residuals in the max norm."""
    primal = max((float(np.max(np.abs(gammas[a] - tau[idx]))) for a, idx in index.items() if len(idx)), default=0.0)
    dual = float(np.max(np.abs(tau - tau_prev))) if len(tau) else 0.0
    return Residuals(primal, dual)


@dataclass
class ConsensusState:
    """The coordinator's ADMM memory: tau, every area's dual and newest gamma."""

    index: dict[int, np.ndarray]
    rho: float
    tau: np.ndarray
    lams: dict[int, np.ndarray]
    gammas: dict[int, np.ndarray]

    @classmethod
    def start(cls, index: Mapping[int, np.ndarray], rho: float, tau0: np.ndarray) -> ConsensusState:
        """Duals at zero and every area's gamma at the starting tau (what a silent area contributes)."""
        index = {a: np.asarray(i, dtype=int) for a, i in index.items()}
        tau0 = np.asarray(tau0, dtype=float).copy()
        return cls(
            index=dict(index),
            rho=float(rho),
            tau=tau0,
            lams={a: np.zeros(len(i)) for a, i in index.items()},
            gammas={a: tau0[i].copy() for a, i in index.items()},
        )

    def local_view(self, area: int) -> tuple[np.ndarray, np.ndarray]:
        """(tau, lambda) restricted to the area's entries: what its broadcast carries."""
        return self.tau[self.index[area]].copy(), self.lams[area].copy()

    def accept(self, area: int, gamma: np.ndarray) -> None:
        """Keep an area's newest gamma (a late area keeps its previous one)."""
        gamma = np.asarray(gamma, dtype=float)
        if gamma.shape != (len(self.index[area]),) or not np.all(np.isfinite(gamma)):
            n = len(self.index[area])
            raise ValueError(f"area {area}: gamma of shape {gamma.shape} is not {n} finite entries")
        self.gammas[area] = gamma.copy()

    def step(self) -> Residuals:
        """Global then dual update with the gammas held now; returns the residuals of this step."""
        tau_prev = self.tau
        self.tau = global_update(self.gammas, self.lams, self.index, len(tau_prev), self.rho)
        for area, idx in self.index.items():
            self.lams[area] = dual_update(self.lams[area], self.gammas[area], self.tau[idx], self.rho)
        return residuals(self.gammas, self.index, self.tau, tau_prev)


def stop_reason(res: Residuals, iteration: int, epsilon: float, max_iter: int, *, fresh: bool = True) -> str | None:
    """``"converged"`` or ``"max_iter"`` when the run must stop after ``iteration`` (1-based count).

    ``fresh`` says whether every area contributed a new gamma in this iteration. Convergence is only
    declared then: with stale gammas the residuals can vanish while an area is stuck on old values.
    """
    if fresh and res.converged(epsilon):
        return "converged"
    if iteration >= max_iter:
        return "max_iter"
    return None
