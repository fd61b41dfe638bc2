"""Stopping rules: the paper's max-norm test, and a per-quantity test in physical units (Boyd s. 3.3.1).

The consensus entries are of three kinds: squared voltage magnitudes w (pu^2, the same in every power
base) and active and reactive tie flows P and Q (pu of the power base). ``Quantities`` says which
entry is which and what the power base is, as plain arrays, so the coordinator needs no feeder.

Physical rule, per quantity g in (w, P, Q), with the P and Q entries converted to kW and kvar:

    primal:  ||gamma_A - tau||_2 (stacked over areas)  <=  sqrt(p_g) eps_abs_g + eps_rel max(||gamma||, ||tau||)
    dual:    ||tau(k) - tau(k-1)||_2 (stacked)          <=  sqrt(p_g) eps_abs_g + eps_rel ||lambda / rho||

The dual test is Boyd's ``||s|| = ||rho (tau(k) - tau(k-1))||`` divided by rho, so both tests are in
the quantity's own unit and ``eps_abs_g`` reads as "every entry to within eps_abs". Changing the power
base changes the pu numbers, not the physical ones: the decision is the same.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

KINDS = ("w", "P", "Q")
KIND_CODE = {name: i for i, name in enumerate(KINDS)}


@dataclass(frozen=True)
class Quantities:
    """What each global consensus entry is: ``kind[i]`` in 0 (w), 1 (P), 2 (Q); the power base in kW."""

    kind: np.ndarray
    s_base_kw: float

    @classmethod
    def from_names(cls, names: list[str] | tuple[str, ...], s_base_kw: float) -> Quantities:
        try:
            kind = np.array([KIND_CODE[n] for n in names], dtype=int)
        except KeyError as exc:
            raise ValueError(f"consensus entry quantity {exc} is not w, P or Q") from None
        if not s_base_kw > 0:
            raise ValueError(f"power base {s_base_kw!r} kW must be positive")
        return cls(kind, float(s_base_kw))

    @property
    def to_physical(self) -> np.ndarray:
        """Per entry: the factor from pu to the physical unit (1 for w; the base in kW for P and Q)."""
        f = np.ones(len(self.kind))
        f[self.kind > 0] = self.s_base_kw
        return f


@dataclass(frozen=True)
class Tolerances:
    """Absolute tolerances per quantity (w in pu^2, P and Q in kW / kvar) and one relative tolerance."""

    eps_abs_w: float = 1e-6
    eps_abs_kw: float = 0.01
    eps_rel: float = 1e-5

    def eps_abs(self, kind: int) -> float:
        return self.eps_abs_w if kind == 0 else self.eps_abs_kw


@dataclass(frozen=True)
class QuantityResidual:
    """One quantity's residual norms (physical units) and their tolerances; ``rel_*`` are unit-free ratios."""

    primal: float
    dual: float
    eps_primal: float
    eps_dual: float
    rel_primal: float  # ||r|| / max(||gamma||, ||tau||)
    rel_dual: float  # ||rho dtau|| / ||lambda||

    @property
    def ok(self) -> bool:
        return self.primal <= self.eps_primal and self.dual <= self.eps_dual


def quantity_residuals(
    *,
    gammas: Mapping[int, np.ndarray],
    lams: Mapping[int, np.ndarray],
    rhos: Mapping[int, np.ndarray],
    index: Mapping[int, np.ndarray],
    tau: np.ndarray,
    tau_prev: np.ndarray,
    quantities: Quantities,
    tol: Tolerances,
) -> dict[str, QuantityResidual]:
    """Per-quantity residuals of one step in physical units (see the module docstring)."""
    areas = [a for a, idx in index.items() if len(idx)]
    if not areas:
        return {}
    cat = np.concatenate([np.asarray(index[a], dtype=int) for a in areas])
    return stacked_quantity_residuals(
        cat=cat, gamma=np.concatenate([gammas[a] for a in areas]), lam=np.concatenate([lams[a] for a in areas]),
        rho=np.concatenate([rhos[a] for a in areas]), tau=tau, tau_prev=tau_prev, quantities=quantities, tol=tol)


def stacked_quantity_residuals(
    *,
    cat: np.ndarray,
    gamma: np.ndarray,
    lam: np.ndarray,
    rho: np.ndarray,
    tau: np.ndarray,
    tau_prev: np.ndarray,
    quantities: Quantities,
    tol: Tolerances,
) -> dict[str, QuantityResidual]:
    """``quantity_residuals`` on the areas' entries stacked into one vector: ``cat[j]`` is the global
    position of stacked entry j, ``gamma``, ``lam`` and ``rho`` its values. A fixed number of vector
    operations whatever the number of areas (the coordinator runs this every iteration)."""
    if not len(cat):
        return {}
    kinds = quantities.kind[cat]
    f = quantities.to_physical[cat]
    tau_s, dtau = tau[cat], tau[cat] - tau_prev[cat]
    r = (gamma - tau_s) * f
    d = dtau * f
    g = gamma * f
    t = tau_s * f
    lam_over_rho = lam / rho * f  # lambda / rho in the primal's unit
    s = rho * dtau  # Boyd's s in pu dual units (for the unit-free ratio)
    out: dict[str, QuantityResidual] = {}
    for g_code in np.unique(kinds):
        m = kinds == g_code
        n = int(np.count_nonzero(m))
        eps_abs = tol.eps_abs(int(g_code)) * np.sqrt(n)
        nr, nd = float(np.linalg.norm(r[m])), float(np.linalg.norm(d[m]))
        scale_p = max(float(np.linalg.norm(g[m])), float(np.linalg.norm(t[m])))
        out[KINDS[g_code]] = QuantityResidual(
            primal=nr,
            dual=nd,
            eps_primal=eps_abs + tol.eps_rel * scale_p,
            eps_dual=eps_abs + tol.eps_rel * float(np.linalg.norm(lam_over_rho[m])),
            rel_primal=nr / max(scale_p, 1e-12),
            rel_dual=float(np.linalg.norm(s[m])) / max(float(np.linalg.norm(lam[m])), 1e-12),
        )
    return out


def all_ok(by_quantity: Mapping[str, QuantityResidual]) -> bool:
    return all(q.ok for q in by_quantity.values())
