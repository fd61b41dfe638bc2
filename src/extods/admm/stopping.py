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
    f = quantities.to_physical
    parts: dict[str, list[list[np.ndarray]]] = {}
    for area, idx in index.items():
        if not len(idx):
            continue
        kinds = quantities.kind[idx]
        fa = f[idx]
        r = (gammas[area] - tau[idx]) * fa
        d = (tau[idx] - tau_prev[idx]) * fa
        g = gammas[area] * fa
        t = tau[idx] * fa
        lam_over_rho = lams[area] / rhos[area] * fa  # lambda / rho in the primal's unit
        s = rhos[area] * (tau[idx] - tau_prev[idx])  # Boyd's s in pu dual units (for the unit-free ratio)
        lam = lams[area]
        for g_code in np.unique(kinds):
            m = kinds == g_code
            bucket = parts.setdefault(KINDS[g_code], [[], [], [], [], [], [], []])
            for slot, arr in enumerate((r, d, g, t, lam_over_rho, s, lam)):
                bucket[slot].append(arr[m])
    out: dict[str, QuantityResidual] = {}
    for name, bucket in parts.items():
        r, d, g, t, lor, s, lam = (np.concatenate(b) for b in bucket)
        n = len(r)
        eps_abs = tol.eps_abs(KIND_CODE[name]) * np.sqrt(n)
        nr, nd = float(np.linalg.norm(r)), float(np.linalg.norm(d))
        scale_p = max(float(np.linalg.norm(g)), float(np.linalg.norm(t)))
        out[name] = QuantityResidual(
            primal=nr,
            dual=nd,
            eps_primal=eps_abs + tol.eps_rel * scale_p,
            eps_dual=eps_abs + tol.eps_rel * float(np.linalg.norm(lor)),
            rel_primal=nr / max(scale_p, 1e-12),
            rel_dual=float(np.linalg.norm(s)) / max(float(np.linalg.norm(lam)), 1e-12),
        )
    return out


def all_ok(by_quantity: Mapping[str, QuantityResidual]) -> bool:
    return all(q.ok for q in by_quantity.values())
