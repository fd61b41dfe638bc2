"""The penalty rho: per-entry values from physical settings, and residual balancing (Boyd s. 3.4.1).

Physical rho: one value for w (per pu^2) and one for P and Q (per MW^2), converted to the pu of the
power base (rho_pu = rho_mw * S_base_MVA^2), so the same settings give the same ADMM iterates whatever
the base. ``rho_pu`` (one number for every entry) is the paper's setting and keeps its numbers.

Residual balancing (He, Yang, Wang 2000; Boyd s. 3.4.1), per quantity: compare the unit-free relative
residuals r_rel = ||r|| / max(||gamma||, ||tau||) and s_rel = ||rho dtau|| / ||lambda||; if r_rel > mu s_rel
multiply that quantity's rho by t, if s_rel > mu r_rel divide it by t. The coordinator keeps the
unscaled dual lambda, so nothing else changes with rho; rho changes only in an iteration where every
area's update was fresh (a reused gamma was computed under the old rho and would misjudge the balance),
at most every ``interval`` iterations and at most ``max_changes`` times (after that rho is fixed and
plain ADMM's convergence argument applies), and not once both residuals are near their tolerance.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from extods.admm.stopping import KIND_CODE, Quantities, QuantityResidual


def entry_rho(quantities: Quantities, *, rho_w: float, rho_pq_mw: float) -> np.ndarray:
    """Per global entry rho in pu from physical settings (w: per pu^2; P and Q: per MW^2)."""
    s_base_mva = quantities.s_base_kw / 1000.0
    out = np.full(len(quantities.kind), float(rho_w))
    out[quantities.kind > 0] = float(rho_pq_mw) * s_base_mva**2
    return out


@dataclass(frozen=True)
class BalancingSettings:
    mu: float = 10.0
    t: float = 2.0
    interval: int = 5
    max_changes: int = 30
    near_tolerance: float = 3.0  # no change once both residuals are within this factor of their tolerance
    rho_min_ratio: float = 1e-4  # rho stays within [ratio, 1/ratio] x its starting value
    after_iteration: int = 2  # the first iterations move from the starting point: no verdict yet
    scope: str = "quantity"  # quantity: one rho per quantity; area: one per area and quantity

    def __post_init__(self) -> None:
        if self.scope not in ("quantity", "area"):
            raise ValueError(f"residual balancing scope {self.scope!r}: must be quantity or area")


class ResidualBalancing:
    """Decides per quantity when rho changes; the caller applies the returned per-entry factors."""

    def __init__(self, quantities: Quantities, rho0: np.ndarray, settings: BalancingSettings | None = None) -> None:
        self.quantities = quantities
        self.settings = settings or BalancingSettings()
        self.rho0 = np.asarray(rho0, dtype=float).copy()
        self.changes = 0
        self.last_change = -(10**9)

    def factors(self, k: int, by_quantity: Mapping[str, QuantityResidual], rho: np.ndarray, *, fresh: bool
                ) -> np.ndarray | None:
        """Per-entry multipliers of rho after iteration ``k`` (0-based), or None for no change."""
        cfg = self.settings
        if (not fresh or self.changes >= cfg.max_changes or k < cfg.after_iteration
                or k - self.last_change < cfg.interval):
            return None
        mult = np.ones(len(rho))
        changed = False
        for name, q in by_quantity.items():
            near = q.primal <= cfg.near_tolerance * q.eps_primal and q.dual <= cfg.near_tolerance * q.eps_dual
            if near:
                continue
            if q.rel_primal > cfg.mu * q.rel_dual:
                step = cfg.t
            elif q.rel_dual > cfg.mu * q.rel_primal:
                step = 1.0 / cfg.t
            else:
                continue
            m = self.quantities.kind == KIND_CODE[name]
            new = np.clip(rho[m] * step, self.rho0[m] * cfg.rho_min_ratio, self.rho0[m] / cfg.rho_min_ratio)
            if np.allclose(new, rho[m]):
                continue
            mult[m] = new / rho[m]
            changed = True
        if not changed:
            return None
        self.changes += 1
        self.last_change = k
        return mult
