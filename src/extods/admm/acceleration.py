"""Acceleration of the coordinator's ADMM map: over-relaxation and safeguarded Anderson (type II).

One ADMM iteration is a map x -> g(x) on x = (tau, lambda): the coordinator broadcasts x, the areas
solve, and the global and dual updates give g(x). Only the coordinator changes; agents keep solving
the same QP for whatever (tau, lambda) they receive.

- Over-relaxation (Boyd s. 3.4.3): the global and dual updates use gamma_hat = alpha gamma +
  (1 - alpha) tau_old instead of gamma (alpha in 1.5..1.8); see ``extods.admm.consensus``.
- Anderson type II (Walker and Ni 2011; the safeguard after Zhang, O'Donoghue and Boyd 2020): keep the
  last ``memory`` pairs (x_j, g_j); with f = g - x, take theta = argmin ||f_k - dF theta|| (a small
  regularised least-squares problem) and broadcast x_aa = g_k - dG theta. When the areas have answered
  x_aa, its residual ||f(x_aa)|| must be below the residual of the point x_aa was built from; otherwise
  x_aa is rejected, the memory is cleared and the plain step g_k (already known) is broadcast instead.
  Vectors are measured in the ADMM norm (tau weighted by sqrt(rho), lambda by 1/sqrt(rho)), so the
  combined residual is Goldstein et al.'s rho ||d tau||^2 + ||d lambda||^2 / rho.
- Staleness: with a reused gamma the map was not evaluated at x. ``stale = "clear"`` drops the memory
  and takes the plain step in such an iteration; ``stale = "skip"`` takes the plain step but keeps the
  memory (the stale sample is left out, a pending candidate is neither accepted nor rejected);
  ``stale = "keep"`` uses the sample anyway.
"""

from __future__ import annotations

import collections
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class AndersonSettings:
    memory: int = 10
    regularization: float = 1e-8  # relative Tikhonov term of the least-squares problem
    stale: str = "skip"  # clear | skip | keep
    max_step_ratio: float = 10.0  # reject an extrapolation farther than this x the plain step


class Anderson:
    """Safeguarded type-II Anderson acceleration on vectors in the ADMM norm."""

    def __init__(self, settings: AndersonSettings | None = None) -> None:
        self.settings = settings or AndersonSettings()
        if self.settings.stale not in ("clear", "skip", "keep"):
            raise ValueError(f"Anderson stale = {self.settings.stale!r}: must be clear, skip or keep")
        self._x: collections.deque[np.ndarray] = collections.deque(maxlen=self.settings.memory + 1)
        self._g: collections.deque[np.ndarray] = collections.deque(maxlen=self.settings.memory + 1)
        self._candidate = False  # is the point just evaluated an extrapolation?
        self._ref = np.inf  # ||f|| of the point the candidate was built from
        self._fallback: np.ndarray | None = None
        self.accepted = 0
        self.rejected = 0
        self.cleared = 0
        self.skipped = 0

    def reset(self) -> None:
        """Forget the memory (the map changed, e.g. rho)."""
        self._x.clear()
        self._g.clear()
        self._candidate = False
        self._fallback = None
        self._ref = np.inf

    def step(self, x: np.ndarray, g: np.ndarray, *, fresh: bool = True) -> np.ndarray:
        """The next point to broadcast, given the point evaluated (``x``) and the ADMM step from it (``g``)."""
        f = g - x
        nf = float(np.linalg.norm(f))
        if not fresh and self.settings.stale == "skip":
            self.skipped += 1
            self._candidate = False
            return g
        if self._candidate:
            self._candidate = False
            if not fresh and self.settings.stale == "clear":
                self.cleared += 1
                self.reset()
                return g
            if not nf < self._ref:
                self.rejected += 1
                fallback = self._fallback
                self.reset()
                return g if fallback is None else fallback
            self.accepted += 1
        elif not fresh and self.settings.stale == "clear":
            self.cleared += 1
            self.reset()
            return g
        self._x.append(x.copy())
        self._g.append(g.copy())
        if len(self._x) < 2:
            return g
        xs = np.array(self._x)
        gs = np.array(self._g)
        fs = gs - xs
        d_f = np.diff(fs, axis=0).T  # columns f_{j+1} - f_j
        d_g = np.diff(gs, axis=0).T
        theta = _regularised_lstsq(d_f, f, self.settings.regularization)
        x_aa = g - d_g @ theta
        if not np.all(np.isfinite(x_aa)) or np.linalg.norm(x_aa - g) > self.settings.max_step_ratio * max(nf, 1e-300):
            return g
        self._candidate = True
        self._ref = nf
        self._fallback = g.copy()
        return x_aa


def _regularised_lstsq(a: np.ndarray, b: np.ndarray, reg: float) -> np.ndarray:
    """argmin ||a theta - b||^2 + reg ||a||_F^2 ||theta||^2 (normal equations: a is tall and thin)."""
    ata = a.T @ a
    lam = reg * max(float(np.trace(ata)), 1e-300)
    return np.linalg.solve(ata + lam * np.eye(ata.shape[0]), a.T @ b)


@dataclass(frozen=True)
class NesterovSettings:
    eta: float = 0.999  # restart when the combined residual does not drop below eta x the previous one
    stale: str = "restart"  # an iteration with a reused gamma: restart the momentum (restart) or ignore it (keep)


class Nesterov:
    """Fast ADMM with restart (Goldstein, O'Donoghue, Setzer and Baraniuk 2014) on the same map x -> g(x).

    y_k = g(x_k) is the plain step; the next point is y_k + (a_k - 1) / a_{k+1} (y_k - y_{k-1}) with
    a_{k+1} = (1 + sqrt(1 + 4 a_k^2)) / 2, as long as the combined residual ||g(x_k) - x_k|| (ADMM norm) drops
    below ``eta`` times the previous one; otherwise the momentum restarts (a = 1, the next point is y_k).
    """

    def __init__(self, settings: NesterovSettings | None = None) -> None:
        self.settings = settings or NesterovSettings()
        if self.settings.stale not in ("restart", "keep"):
            raise ValueError(f"Nesterov stale = {self.settings.stale!r}: must be restart or keep")
        self._a = 1.0
        self._y_prev: np.ndarray | None = None
        self._c_prev = np.inf
        self.restarts = 0

    def reset(self) -> None:
        self._a = 1.0
        self._y_prev = None
        self._c_prev = np.inf

    def step(self, x: np.ndarray, g: np.ndarray, *, fresh: bool = True) -> np.ndarray:
        c = float(np.linalg.norm(g - x))
        if (not fresh and self.settings.stale == "restart") or not c < self.settings.eta * self._c_prev:
            self.restarts += 1
            self._a = 1.0
            self._y_prev = g.copy()
            self._c_prev = c
            return g
        a_next = (1.0 + np.sqrt(1.0 + 4.0 * self._a * self._a)) / 2.0
        y_prev = g if self._y_prev is None else self._y_prev
        out = g + (self._a - 1.0) / a_next * (g - y_prev)
        self._a = a_next
        self._y_prev = g.copy()
        self._c_prev = c
        return out
