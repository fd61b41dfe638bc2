"""The coordinator's side of ALADIN: the coupled QP over every area's answer, and the dual update.

Area i answered the broadcast c_i = rho_i tau_i - lambda_i with its shared values y_i, the gradient g_i of
its condensed objective there (g_i = c_i - rho_i y_i) and its curvature W_i = dy_i/dc_i
(``extods.aladin.sensitivity``). Locally y_i(c) = y_i + W_i (c - c_i). The coupled QP asks for the global
tau and new broadcasts c_i + d_i under which every area's local model agrees with tau and the duals balance:

    W_i d_i - E_i tau = -y_i                       (every area: its model meets tau)
    -sum_i E_i' d_i + (sum_i E_i' rho_i E_i) tau = sum_i E_i' c_i     (sum_i E_i' lambda_i = 0)

with lambda_i = rho_i E_i tau - c_i - d_i. It is the KKT system of the ALADIN coupled QP
min sum_i g_i' ds_i + 1/2 ds_i' H_i ds_i s.t. consensus, written with W_i = (H_i + rho_i)^-1 so that an
entry the area pins (W_i = 0, H_i infinite) needs no inversion. The matrix is symmetric; ``delta`` on the
W blocks is the coupling slack: an area may miss tau by delta d_i, at the price 1 / (2 delta) |.|^2.

Any fixed point (tau and lambda unchanged, every area fresh) is the consensus optimum whatever W_i: then
d_i = 0, so y_i = E_i tau and the duals balance, the KKT conditions of the whole problem. A wrong curvature
can slow the method, never move its result (and the final audit re-solves every area from its payload).

Globalisation (docs/coordination.md says what was measured): the step to the QP's solution is damped by
``damping`` while any area's active set (the digest its answer carries) changed since its previous answer,
or after a full step that did not lower the primal residual by 10 % (a cycle), full otherwise;
a QP whose slack exceeds ``slack_tol`` (the areas' linear models cannot meet: stale active sets)
is replaced by one consensus ADMM round on the same answers.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, fields

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from extods.admm.consensus import Residuals
from extods.admm.stopping import Quantities, Tolerances
from extods.aladin.sensitivity import unpack_symmetric

#: what the gradient an agent sends may differ from rho (tau - gamma) - lambda (its proximal optimality)
GRADIENT_TOL_ABS = 1e-6
GRADIENT_TOL_REL = 1e-6
#: how far the curvature's eigenvalues may leave [0, 1 / rho] (solver round-off, regularisation)
CURVATURE_TOL_REL = 1e-3


@dataclass(frozen=True)
class AladinMethod:
    """How the coordinator runs ALADIN (``[aladin]`` in the case file, docs/config.md)."""

    tolerances: Tolerances = field(default_factory=Tolerances)
    quantities: Quantities | None = None
    damping: float = 0.5  # step factor while active sets change (1: full steps always)
    delta: float = 1e-9  # coupling slack regularisation, times 1 / rho
    slack_tol_pu: float = 1e-5  # largest coupling slack (pu) before the round falls back to ADMM
    fallback: str = "admm"  # admm | none
    damp_on_stall: bool = True  # damp too after a full step that did not lower the primal residual by 10 %

    def __post_init__(self) -> None:
        if not 0.0 < self.damping <= 1.0:
            raise ValueError(f"aladin damping = {self.damping!r}: must be in (0, 1]")
        if self.fallback not in ("admm", "none"):
            raise ValueError(f"aladin fallback = {self.fallback!r}: must be admm or none")


def check_answer(msg: object, tau: np.ndarray, lam: np.ndarray, rho: np.ndarray) -> str | None:
    """None when an answer's ALADIN fields are plausible for the broadcast (tau, lam, rho), else one line.

    The gradient must be the proximal step's rho (tau - gamma) - lambda; the curvature a symmetric matrix with
    eigenvalues in [0, 1 / rho] (what the sensitivity of a rho-strongly convex proximal problem is)."""
    n = len(tau)
    gradient = np.asarray(getattr(msg, "gradient", np.zeros(0)), dtype=float)
    packed = np.asarray(getattr(msg, "curvature", np.zeros(0)), dtype=float)
    if gradient.shape != (n,):
        return f"gradient has {gradient.size} values, expected {n}"
    if not np.all(np.isfinite(gradient)) or not np.all(np.isfinite(packed)):
        return "gradient or curvature not finite"
    try:
        w = unpack_symmetric(packed, n)
    except ValueError as exc:
        return str(exc)
    expect = rho * (tau - np.asarray(msg.gamma, dtype=float)) - lam
    off = np.abs(gradient - expect)
    bad = np.flatnonzero(off > GRADIENT_TOL_ABS + GRADIENT_TOL_REL * np.abs(expect))
    if len(bad):
        i = int(bad[0])
        return f"gradient[{i}] = {gradient[i]:.6g} is not rho (tau - gamma) - lambda = {expect[i]:.6g}"
    if n:
        eig = np.linalg.eigvalsh(w)
        top = 1.0 / float(np.min(rho))
        if eig[0] < -CURVATURE_TOL_REL * top or eig[-1] > top * (1 + CURVATURE_TOL_REL):
            return f"curvature eigenvalues [{eig[0]:.3g}, {eig[-1]:.3g}] outside [0, 1/rho = {top:.3g}]"
    return None


@dataclass
class AladinState:
    """The coordinator's ALADIN memory, with ConsensusState's interface (the iteration window drives both).

    The penalty is the configuration's scalar rho on every entry for the whole run (the broadcasts carry no
    rho). ``answers``: every area's newest used answer (a late area's stays, as ADMM keeps its gamma).
    """

    index: dict[int, np.ndarray]
    rho0: float
    tau: np.ndarray
    lams: dict[int, np.ndarray]
    gammas: dict[int, np.ndarray]
    method: AladinMethod = field(default_factory=AladinMethod)
    answers: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = field(default_factory=dict)  # y, c, W
    k: int = -1
    full_steps: int = 0
    damped_steps: int = 0
    admm_steps: int = 0
    max_slack_pu: float = 0.0
    _stalled: bool = False
    _last_primal: float = float("inf")
    wants_curvature: bool = True  # the broadcasts ask for the ALADIN answer
    fixed_rho: bool = True
    _changed: set[int] = field(default_factory=set)
    _digests: dict[int, int] = field(default_factory=dict)
    _start: tuple[dict[int, np.ndarray], float, np.ndarray, AladinMethod] | None = field(default=None, repr=False)

    @classmethod
    def start(cls, index: Mapping[int, np.ndarray], rho: float, tau0: np.ndarray,
              method: AladinMethod | None = None) -> AladinState:
        index = {a: np.asarray(i, dtype=int) for a, i in index.items()}
        tau0 = np.asarray(tau0, dtype=float).copy()
        method = method or AladinMethod()
        state = cls(index=dict(index), rho0=float(rho), tau=tau0, lams={a: np.zeros(len(i)) for a, i in index.items()},
                    gammas={a: tau0[i].copy() for a, i in index.items()}, method=method)
        state._start = (state.index, state.rho0, tau0.copy(), method)
        return state

    def new_period(self, *, cold: bool = False) -> None:
        """Warm: tau, duals and answers stay (every area answers again first). Cold: back to the start."""
        if cold:
            if self._start is None:
                raise ValueError("a cold start needs a state made by AladinState.start")
            fresh = AladinState.start(*self._start)
            for f in fields(self):
                setattr(self, f.name, getattr(fresh, f.name))

    # -- ConsensusState's interface ----------------------------------------------------------------
    def area_rho(self, area: int) -> np.ndarray:
        return np.full(len(self.index[area]), self.rho0)

    def local_view(self, area: int) -> tuple[np.ndarray, np.ndarray]:
        return self.tau[self.index[area]].copy(), self.lams[area].copy()

    def broadcast_rho(self, area: int) -> np.ndarray | None:
        return None

    def check_answer(self, area: int, msg: object, tau: np.ndarray, lam: np.ndarray) -> str | None:
        return check_answer(msg, np.asarray(tau, dtype=float), np.asarray(lam, dtype=float), self.area_rho(area))

    def accept_update(self, area: int, msg: object) -> None:
        """Keep an area's newest answer (checked by ``check_answer`` first)."""
        n = len(self.index[area])
        gamma = np.asarray(msg.gamma, dtype=float)
        gradient = np.asarray(getattr(msg, "gradient", np.zeros(0)), dtype=float)
        if gamma.shape != (n,) or gradient.shape != (n,) or not np.all(np.isfinite(gamma)):
            raise ValueError(f"area {area}: an ALADIN answer needs {n} finite gamma and gradient values")
        w = unpack_symmetric(np.asarray(getattr(msg, "curvature", np.zeros(0)), dtype=float), n)
        digest = int(getattr(msg, "active_set", 0))
        if self._digests.get(area) != digest:
            self._changed.add(area)
        self._digests[area] = digest
        c = gradient + self.area_rho(area) * gamma
        self.answers[area] = (gamma.copy(), c, w)
        self.gammas[area] = gamma.copy()

    def accept(self, area: int, gamma: np.ndarray) -> None:  # an answer without curvature: never used
        raise ValueError(f"area {area}: ALADIN needs the answer's gradient and curvature")

    # -- one step ----------------------------------------------------------------------------------
    def _model(self, area: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(y, c, W) of the area's newest answer; before any, its starting copy, pinned (W = 0)."""
        if area in self.answers:
            return self.answers[area]
        n = len(self.index[area])
        tau_a, lam_a = self.local_view(area)
        return tau_a, self.area_rho(area) * tau_a - lam_a, np.zeros((n, n))

    def coupled_qp(self) -> tuple[np.ndarray, dict[int, np.ndarray], float]:
        """(tau, lambda per area, the largest coupling slack in pu) of the coupled QP over the held answers."""
        areas = sorted(self.index)
        n_g = len(self.tau)
        delta = self.method.delta / self.rho0
        blocks, e_rows, e_cols, rhs_top = [], [], [], []
        weight = np.zeros(n_g)
        c_sum = np.zeros(n_g)
        offset = 0
        models = {a: self._model(a) for a in areas}
        for a in areas:
            y, c, w = models[a]
            idx = self.index[a]
            blocks.append(sp.csr_matrix(w + delta * np.eye(len(idx))))
            e_rows.append(offset + np.arange(len(idx)))
            e_cols.append(idx)
            rhs_top.append(-y)
            np.add.at(weight, idx, self.area_rho(a))
            np.add.at(c_sum, idx, c)
            offset += len(idx)
        n_d = offset
        e = sp.csr_matrix((np.ones(n_d), (np.concatenate(e_rows), np.concatenate(e_cols))), shape=(n_d, n_g))
        kkt = sp.bmat([[sp.block_diag(blocks, format="csr"), -e], [-e.T, sp.diags(weight)]], format="csc")
        rhs = np.concatenate([np.concatenate(rhs_top), c_sum])
        lu = spla.splu(kkt)
        sol = lu.solve(rhs)
        sol += lu.solve(rhs - kkt @ sol)
        d_all, tau = sol[:n_d], sol[n_d:]
        lams, slack = {}, 0.0
        for a, part in zip(areas, np.split(d_all, np.cumsum([len(self.index[a]) for a in areas])[:-1]), strict=True):
            y, c, _ = models[a]
            lams[a] = self.area_rho(a) * tau[self.index[a]] - c - part
            if len(part):
                slack = max(slack, float(np.max(np.abs(delta * part))))
        return tau, lams, slack

    def _admm_round(self) -> tuple[np.ndarray, dict[int, np.ndarray]]:
        """One consensus ADMM step on the held shared values (the fallback of an inconsistent coupled QP)."""
        n_g = len(self.tau)
        total, count = np.zeros(n_g), np.zeros(n_g)
        for a, idx in self.index.items():
            np.add.at(total, idx, self.gammas[a] + self.lams[a] / self.rho0)
            np.add.at(count, idx, 1.0)
        tau = total / np.maximum(count, 1.0)
        return tau, {a: self.lams[a] + self.rho0 * (self.gammas[a] - tau[idx]) for a, idx in self.index.items()}

    def step(self, fresh: bool = True) -> Residuals:
        """The coupled QP (or its fallback), the damped move to it; the residuals of this round."""
        self.k += 1
        m = self.method
        tau_prev = self.tau
        tau_qp, lam_qp, slack = self.coupled_qp()
        self.max_slack_pu = max(self.max_slack_pu, slack)
        if slack > m.slack_tol_pu and m.fallback == "admm":
            tau_qp, lam_qp = self._admm_round()
            alpha = 1.0
            self.admm_steps += 1
        elif (self._changed or self._stalled) and m.damping < 1.0:
            alpha = m.damping
            self.damped_steps += 1
        else:
            alpha = 1.0
            self.full_steps += 1
        self._changed = set()
        primal_v = np.concatenate([self.gammas[a] - tau_qp[i] for a, i in self.index.items()]) if self.index else []
        cat = np.concatenate(list(self.index.values())) if self.index else np.zeros(0, dtype=int)
        dual_v = tau_qp - tau_prev
        self.tau = tau_prev + alpha * dual_v
        self.lams = {a: self.lams[a] + alpha * (lam_qp[a] - self.lams[a]) for a in self.index}
        primal = float(np.max(np.abs(primal_v))) if len(cat) else 0.0
        dual = float(np.max(np.abs(dual_v))) if len(dual_v) else 0.0
        self._stalled = m.damp_on_stall and alpha == 1.0 and primal > 0.9 * self._last_primal
        self._last_primal = primal
        ok = None
        if m.quantities is not None:
            ok = self._within_tolerances(np.asarray(primal_v), cat, dual_v) and alpha == 1.0
        return Residuals(primal, dual, ok)

    def _within_tolerances(self, primal_v: np.ndarray, cat: np.ndarray, dual_v: np.ndarray) -> bool:
        """Every entry's primal and dual change within its quantity's absolute tolerance (pu^2 for w, kW/kvar)."""
        q = self.method.quantities
        tol = self.method.tolerances
        assert q is not None
        phys = q.to_physical
        limit = np.where(q.kind == 0, tol.eps_abs_w, tol.eps_abs_kw)
        return bool(np.all(np.abs(primal_v) * phys[cat] <= limit[cat]) and np.all(np.abs(dual_v) * phys <= limit))

    def describe(self) -> dict[str, object]:
        """What summary.json's ``admm`` (the coordination method's block) says of ALADIN."""
        tol = self.method.tolerances
        return {"method": "aladin", "stopping": "aladin", "rho": self.rho0, "damping": self.method.damping,
                "full_steps": self.full_steps, "damped_steps": self.damped_steps, "admm_steps": self.admm_steps,
                "max_coupling_slack_pu": self.max_slack_pu,
                "tolerances": {"eps_abs_w": tol.eps_abs_w, "eps_abs_kw": tol.eps_abs_kw}}

    def acceleration_counters(self) -> dict[str, int]:
        return {}
