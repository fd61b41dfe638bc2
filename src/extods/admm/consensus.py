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
from dataclasses import dataclass, field, fields
from typing import ClassVar

import numpy as np

from extods.admm.acceleration import Anderson, AndersonSettings, Nesterov, NesterovSettings
from extods.admm.penalty import BalancingSettings, ResidualBalancing
from extods.admm.stopping import (
    Quantities,
    QuantityResidual,
    Tolerances,
    all_ok,
    quantity_residuals,
    stacked_quantity_residuals,
)


@dataclass(frozen=True)
class Residuals:
    """Max-norm residuals in pu (the paper's, written to iterations.csv) and the stopping verdict.

    ``ok`` is the verdict of the run's stopping rule when the step computed one (None: the paper rule).
    """

    primal: float
    dual: float
    ok: bool | None = None

    def converged(self, epsilon: float) -> bool:
        if self.ok is not None:
            return self.ok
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


@dataclass(frozen=True)
class ADMMMethod:
    """How the coordinator runs ADMM: the paper's plain method, or the methods of DESIGN section 9.

    ``quantities`` (which entry is w, P or Q; the power base) is needed by the physical stopping rule
    and by residual balancing; ``alpha`` is the over-relaxation factor (1 = none).
    """

    stopping: str = "paper"  # paper (the coordinator's epsilon, max norm) | physical
    tolerances: Tolerances = field(default_factory=Tolerances)
    quantities: Quantities | None = None
    rho: np.ndarray | None = None  # per global entry, pu; None: the scalar of ConsensusState.start
    balancing: BalancingSettings | None = None
    alpha: float = 1.0
    anderson: AndersonSettings | None = None
    nesterov: NesterovSettings | None = None  # instead of Anderson
    name: str = "plain"

    def __post_init__(self) -> None:
        if self.stopping not in ("paper", "physical"):
            raise ValueError(f"stopping = {self.stopping!r}: must be paper or physical")
        if (self.stopping == "physical" or self.balancing is not None) and self.quantities is None:
            raise ValueError("the physical stopping rule and residual balancing need the entries' quantities")
        if not 0.0 < self.alpha < 2.0:
            raise ValueError(f"over-relaxation alpha = {self.alpha!r}: must be in (0, 2)")


@dataclass
class ConsensusState:
    """The coordinator's ADMM memory: tau, every area's dual, newest gamma and penalty (per entry).

    The penalty is always per entry (``rho_entry``; per area and entry in ``rho_by_area`` under residual
    balancing per area). ``fixed_rho``: every entry has the configured scalar ``rho0`` for the whole run (the
    paper's setting): the step then does the paper's arithmetic, and the broadcasts carry no rho (the agents
    keep their configuration's).
    """

    index: dict[int, np.ndarray]
    rho0: float  # the configured scalar rho (summary.json's admm.rho under a fixed rho)
    tau: np.ndarray
    lams: dict[int, np.ndarray]
    gammas: dict[int, np.ndarray]
    rho_entry: np.ndarray  # per global entry, pu
    fixed_rho: bool = True
    method: ADMMMethod = field(default_factory=ADMMMethod)
    rho_by_area: dict[int, np.ndarray] | None = None  # per area and entry (residual balancing per area)
    by_quantity: dict[str, QuantityResidual] = field(default_factory=dict)
    rho_changes: int = 0
    k: int = -1
    _balancer: ResidualBalancing | None = None
    _area_balancers: dict[int, ResidualBalancing] = field(default_factory=dict)
    _anderson: Anderson | Nesterov | None = None
    _stack: tuple[list[int], np.ndarray, list[int]] | None = field(default=None, repr=False)
    _start: tuple[dict[int, np.ndarray], float, np.ndarray, ADMMMethod] | None = field(default=None, repr=False)
    #: the broadcasts ask for no curvature (ALADIN's state, extods.aladin.coupled, says True)
    wants_curvature: ClassVar[bool] = False

    @classmethod
    def start(cls, index: Mapping[int, np.ndarray], rho: float, tau0: np.ndarray,
              method: ADMMMethod | None = None) -> ConsensusState:
        """Duals at zero and every area's gamma at the starting tau (what a silent area contributes)."""
        index = {a: np.asarray(i, dtype=int) for a, i in index.items()}
        tau0 = np.asarray(tau0, dtype=float).copy()
        method = method or ADMMMethod()
        given = method.rho is not None
        rho_entry = np.asarray(method.rho, dtype=float).copy() if given else np.full(len(tau0), float(rho))
        if given and (rho_entry.shape != tau0.shape or not np.all(rho_entry > 0)):
            raise ValueError(f"per-entry rho must be {len(tau0)} positive numbers")
        state = cls(
            index=dict(index),
            rho0=float(rho),
            tau=tau0,
            lams={a: np.zeros(len(i)) for a, i in index.items()},
            gammas={a: tau0[i].copy() for a, i in index.items()},
            rho_entry=rho_entry,
            fixed_rho=not given and method.balancing is None,
            method=method,
        )
        if method.balancing is not None:
            assert method.quantities is not None
            if method.balancing.scope == "area":
                q = method.quantities
                state.rho_by_area = {a: rho_entry[i].copy() for a, i in index.items()}
                state._area_balancers = {
                    a: ResidualBalancing(Quantities(q.kind[i], q.s_base_kw), rho_entry[i], method.balancing)
                    for a, i in index.items()}
            else:
                state._balancer = ResidualBalancing(method.quantities, rho_entry, method.balancing)
        if method.anderson is not None:
            state._anderson = Anderson(method.anderson)
        elif method.nesterov is not None:
            state._anderson = Nesterov(method.nesterov)
        state._start = (state.index, state.rho0, tau0.copy(), method)
        return state

    def new_period(self, *, cold: bool = False) -> None:
        """Before the solve of a new operating period. Warm (the default): tau, the duals and the per-entry
        penalties stay; the acceleration's memory is cleared (the fixed-point map of a new period is another
        one). Cold: everything back to where ``start`` left it."""
        if cold:
            if self._start is None:
                raise ValueError("a cold start needs a state made by ConsensusState.start")
            fresh = ConsensusState.start(*self._start)
            for f in fields(self):
                setattr(self, f.name, getattr(fresh, f.name))
        elif self._anderson is not None:
            self._anderson.reset()

    def area_rho(self, area: int) -> np.ndarray:
        """The penalty of each of the area's entries (pu)."""
        if self.rho_by_area is not None:
            return self.rho_by_area[area].copy()
        return self.rho_entry[self.index[area]].copy()

    def local_view(self, area: int) -> tuple[np.ndarray, np.ndarray]:
        """(tau, lambda) restricted to the area's entries: what its broadcast carries."""
        return self.tau[self.index[area]].copy(), self.lams[area].copy()

    def broadcast_rho(self, area: int) -> np.ndarray | None:
        """The per-entry rho the area's broadcast must carry, or None when the configured scalar applies."""
        return None if self.fixed_rho else self.area_rho(area)

    def accept(self, area: int, gamma: np.ndarray) -> None:
        """Keep an area's newest gamma (a late area keeps its previous one)."""
        gamma = np.asarray(gamma, dtype=float)
        if gamma.shape != (len(self.index[area]),) or not np.all(np.isfinite(gamma)):
            n = len(self.index[area])
            raise ValueError(f"area {area}: gamma of shape {gamma.shape} is not {n} finite entries")
        self.gammas[area] = gamma.copy()

    def check_answer(self, area: int, msg: object, tau: np.ndarray, lam: np.ndarray) -> str | None:
        """What is wrong with an update beyond ``extods.protocol.verify.check_update`` (ADMM: nothing)."""
        return None

    def accept_update(self, area: int, msg: object) -> None:
        """Keep an on-time update's gamma (``accept``)."""
        self.accept(area, msg.gamma)

    # -- one step ----------------------------------------------------------------------------------
    # The step works on every area's entries stacked into one vector (areas in ascending order), so that
    # it costs a fixed number of vector operations plus one concatenation per array, whatever the number
    # of areas: the per-area loops it replaced cost about 40 numpy calls per area and iteration, which at
    # 50 areas made Tcc a few ms for a few hundred shared entries.
    def _layout(self) -> tuple[list[int], np.ndarray, list[int]]:
        """(areas in stacking order, stacked global positions, split points between the areas)."""
        if self._stack is None:
            areas = sorted(self.index)
            cat = (np.concatenate([self.index[a] for a in areas]) if areas else np.zeros(0, dtype=int)).astype(int)
            splits = np.cumsum([len(self.index[a]) for a in areas])[:-1].tolist() if areas else []
            self._stack = (areas, cat, splits)
        return self._stack

    def _stacked_rho(self, areas: list[int], cat: np.ndarray) -> np.ndarray:
        """The penalty of every stacked entry (pu), as ``area_rho`` gives it per area."""
        if self.rho_by_area is not None:
            return np.concatenate([self.rho_by_area[a] for a in areas]) if areas else np.zeros(0)
        return self.rho_entry[cat]

    def _pack(self, tau: np.ndarray, lam: np.ndarray, rho_s: np.ndarray) -> np.ndarray:
        """(tau, stacked lambda) as one vector in the ADMM norm: tau x sqrt(sum of rho), lambda / sqrt(rho)."""
        _, cat, _ = self._layout()
        weight = np.bincount(cat, weights=rho_s, minlength=len(tau))
        return np.concatenate([tau * np.sqrt(weight), lam / np.sqrt(rho_s)])

    def _unpack(self, y: np.ndarray, rho_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        _, cat, _ = self._layout()
        n = len(self.tau)
        weight = np.bincount(cat, weights=rho_s, minlength=n)
        return y[:n] / np.sqrt(weight), y[n:] * np.sqrt(rho_s)

    def step(self, fresh: bool = True) -> Residuals:
        """Global then dual update with the gammas held now; returns the residuals of this step.

        ``fresh``: every area answered this iteration's broadcast (no reused gamma). It gates rho changes
        and Anderson's memory (see extods.admm.penalty and extods.admm.acceleration).
        """
        self.k += 1
        m = self.method
        areas, cat, splits = self._layout()
        tau_prev = self.tau
        n = len(tau_prev)
        gam = np.concatenate([self.gammas[a] for a in areas]) if areas else np.zeros(0)
        lam = np.concatenate([self.lams[a] for a in areas]) if areas else np.zeros(0)
        rho_s = self._stacked_rho(areas, cat)
        hat = gam if m.alpha == 1.0 else m.alpha * gam + (1.0 - m.alpha) * tau_prev[cat]
        if self.fixed_rho:  # one rho: the paper's arithmetic, bit for bit (global_update)
            total = np.bincount(cat, weights=hat + lam / rho_s, minlength=n)
            weight = np.bincount(cat, minlength=n).astype(float)
        else:  # weighted_global_update
            total = np.bincount(cat, weights=rho_s * hat + lam, minlength=n)
            weight = np.bincount(cat, weights=rho_s, minlength=n)
        if np.any(weight == 0):
            missing = np.flatnonzero(weight == 0)[:5].tolist()
            raise ValueError(f"global entries {missing} are held by no area")
        tau_new = total / weight
        lam_new = lam + rho_s * (hat - tau_new[cat])
        primal = float(np.max(np.abs(gam - tau_new[cat]))) if len(cat) else 0.0
        dual = float(np.max(np.abs(tau_new - tau_prev))) if n else 0.0
        ok = None
        if m.quantities is not None:
            self.by_quantity = stacked_quantity_residuals(cat=cat, gamma=gam, lam=lam_new, rho=rho_s, tau=tau_new,
                                                          tau_prev=tau_prev, quantities=m.quantities,
                                                          tol=m.tolerances)
            if m.stopping == "physical":
                ok = all_ok(self.by_quantity)
        by_area = {}
        if self._area_balancers:  # the residuals of each area's own entries, for its own rho
            assert m.quantities is not None
            lams_split = dict(zip(areas, np.split(lam_new, splits), strict=True))
            rhos = dict(zip(areas, np.split(rho_s, splits), strict=True))
            by_area = {a: quantity_residuals(gammas=self.gammas, lams=lams_split, rhos=rhos, index={a: idx},
                                             tau=tau_new, tau_prev=tau_prev, quantities=m.quantities,
                                             tol=m.tolerances) for a, idx in self.index.items()}
        if self._anderson is not None:
            y = self._anderson.step(self._pack(tau_prev, lam, rho_s), self._pack(tau_new, lam_new, rho_s), fresh=fresh)
            tau_new, lam_new = self._unpack(y, rho_s)
        self.tau = tau_new
        self.lams = dict(zip(areas, (x.copy() for x in np.split(lam_new, splits)), strict=True)) if areas else {}
        if self._balancer is not None:
            mult = self._balancer.factors(self.k, self.by_quantity, self.rho_entry, fresh=fresh)
            if mult is not None:
                # the dual lambda is unscaled: it stays; only the penalty of the next local solves changes
                self.rho_entry = self.rho_entry * mult
                self.rho_changes += 1
                if self._anderson is not None:
                    self._anderson.reset()  # the map changed
        if self._area_balancers and self.rho_by_area is not None:
            changed = False
            for a in self.index:
                mult = self._area_balancers[a].factors(self.k, by_area[a], self.rho_by_area[a], fresh=fresh)
                if mult is not None:
                    self.rho_by_area[a] = self.rho_by_area[a] * mult
                    changed = True
            if changed:
                self.rho_changes += 1
                if self._anderson is not None:
                    self._anderson.reset()
        return Residuals(primal, dual, ok)

    def describe(self) -> dict[str, object]:
        """The method and what it did, for summary.json's ``admm``."""
        m = self.method
        out: dict[str, object] = {"method": m.name, "stopping": m.stopping, "alpha": m.alpha}
        if self.fixed_rho:
            out["rho"] = self.rho0
        else:
            out["rho_changes"] = self.rho_changes
            if m.quantities is not None:
                kinds = np.concatenate([m.quantities.kind[i] for i in self.index.values()])
                values = np.concatenate([self.area_rho(a) for a in self.index])
                for code, name in enumerate(("w", "P", "Q")):
                    sel = kinds == code
                    if np.any(sel):
                        out[f"rho_{name}_final"] = float(np.median(values[sel]))
        if m.stopping == "physical":
            out["tolerances"] = {"eps_abs_w": m.tolerances.eps_abs_w, "eps_abs_kw": m.tolerances.eps_abs_kw,
                                 "eps_rel": m.tolerances.eps_rel}
        if self.by_quantity:
            out["residuals"] = {k: {"primal": q.primal, "dual": q.dual, "eps_primal": q.eps_primal,
                                    "eps_dual": q.eps_dual} for k, q in self.by_quantity.items()}
        out.update(self.acceleration_counters())
        return out

    def acceleration_counters(self) -> dict[str, int]:
        if self._anderson is None:
            return {}
        a = self._anderson
        if isinstance(a, Nesterov):
            return {"nesterov_restarts": a.restarts}
        return {"anderson_accepted": a.accepted, "anderson_rejected": a.rejected, "anderson_cleared": a.cleared,
                "anderson_skipped": a.skipped}


def weighted_global_update(
    gammas: Mapping[int, np.ndarray],
    lams: Mapping[int, np.ndarray],
    index: Mapping[int, np.ndarray],
    n_global: int,
    rhos: Mapping[int, np.ndarray],
) -> np.ndarray:
    """tau_i = sum_A (rho_A,i gamma_A,i + lambda_A,i) / sum_A rho_A,i: the global update with per-entry rho
    (with one rho everywhere it is the mean of gamma + lambda / rho, ``global_update``)."""
    total = np.zeros(n_global)
    weight = np.zeros(n_global)
    for area, idx in index.items():
        np.add.at(total, idx, rhos[area] * gammas[area] + lams[area])
        np.add.at(weight, idx, rhos[area])
    if np.any(weight == 0):
        missing = np.flatnonzero(weight == 0)[:5].tolist()
        raise ValueError(f"global entries {missing} are held by no area")
    return total / weight
