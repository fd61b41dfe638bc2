"""The coordinator verifies, not trusts: plausibility of every LocalUpdate and a check of the final result.

An agent holds a valid key, so the codec cannot tell a faulty or hostile one from an honest one. Two
defences, both driven by plain numbers built outside ``protocol/`` from the coordinator's own copy of
the case (``extods.case.bounds``), so that this module needs no power-system code:

- ``check_update``: before an update is used it must be finite, of the right length, its shared
  values inside the area's bounds (``AreaLimits``: physical where the area's QP bounds them, an
  overflow guard where it leaves them free), its objective inside [0, a bound] and its PV setpoints
  inside every unit's capability (0 <= p <= p_avail, p^2 + q^2 <= s^2, up to a tolerance). A failing
  update is dropped and counted ``implausible``.
- ``final_check``: at the end the coordinator computes, with its own copy of the model
  (``Recompute``, injected), the whole feeder's power flow at the final setpoints (the objective and
  voltage band it reports) and every area's problem solved again at the (tau, lambda) that area's last
  used update answered. "converged" needs every area's reported gamma, objective and setpoints to
  agree with that solve within ``VerifySettings``: an area that biases its gamma or lies about its
  objective and still reaches consensus is named instead.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import numpy as np

from extods.solver import SOLVED_STATUSES
from extods.wire.messages import Broadcast, LocalUpdate


@dataclass(frozen=True)
class VerifySettings:
    """Tolerances of the checks (docs/config.md, ``[verify]``)."""

    implausible_limit: int = 5  # this many implausible updates in a row from one area end the run
    # the final audit against the coordinator's own solve; the slack covers another solver or other solver
    # settings (measured, Clarabel with presolve and refinement against ours: gamma 2.3e-6, objective 2.5e-7,
    # setpoints 0.21 kW = 0.4 % of a rating: the split between PV units is weakly determined)
    audit_gamma_tol: float | None = None  # max |reported gamma - own|; None: from the solver's accuracy
    solver_gap_tol: float = 1e-8  # the solver's duality-gap tolerance (Clarabel's tol_gap_abs and tol_gap_rel)
    solver_gap_tol_reduced: float = 5e-5  # ... when it stops "AlmostSolved" (Clarabel's reduced_tol_gap_*)
    audit_objective_tol: float = 1e-5  # |reported objective - own| <= this x (1 + |own|)
    audit_pv_tol_kw: float = 1e-2  # |reported setpoint - own| <= this + audit_pv_tol_rel x the phase's rating
    audit_pv_tol_rel: float = 0.02


@dataclass(frozen=True)
class AreaLimits:
    """Physical bounds of one area's updates, as plain arrays in the area's own orders.

    ``shared_lo``/``shared_hi``: per shared entry (gamma order); ``objective_max``: the largest
    objective the area's QP can have; ``pv_p_max_kw`` and ``pv_s_max_kva``: per PV phase (pinned order),
    available power and rating; ``pv_tol_kw + pv_tol_rel x rating``: slack for solver tolerance.
    """

    shared_lo: np.ndarray
    shared_hi: np.ndarray
    objective_max: float
    pv_p_max_kw: np.ndarray
    pv_s_max_kva: np.ndarray
    pv_tol_kw: float = 1e-3
    pv_tol_rel: float = 0.05  # of the phase's rating: the solver's error grows with the data (diverging runs)
    objective_tol: float = 1e-6
    rho: float = 0.0  # the payload's rho (the broadcast's per-entry rho overrides it); 0: not known


@dataclass(frozen=True)
class AreaAudit:
    """The coordinator's own solve of one area's problem at the broadcast its last used update answered."""

    gamma: np.ndarray
    objective: float
    pv: np.ndarray
    status: str


@dataclass(frozen=True)
class Recomputation:
    """The coordinator's own computation at the end, with its own copy of the model.

    ``objective_by_area``, ``shared``, ``v_min_pu``, ``v_max_pu``: the whole feeder's power flow at the
    final setpoints (``shared`` in the global consensus order); ``audit``: every area's problem solved
    again at the broadcast (tau, lambda) its last used update answered.
    """

    objective_by_area: Mapping[int, float]
    shared: np.ndarray
    v_min_pu: float
    v_max_pu: float
    audit: Mapping[int, AreaAudit] = field(default_factory=dict)
    setpoints: Mapping[int, np.ndarray] = field(default_factory=dict)  # what the power flow was computed at


SOLVED = SOLVED_STATUSES  # exact, case-sensitive (docs/protocol.md); the model side owns the set


def own_setpoints(reported: Mapping[int, np.ndarray], audit: Mapping[int, AreaAudit]) -> dict[int, np.ndarray]:
    """The setpoints of the coordinator's own solve of every area whose solve succeeded (with the reported
    setpoints' length), else the reported ones: what the final power flow is computed at and what is sent."""
    out: dict[int, np.ndarray] = {}
    for a, values in reported.items():
        own = audit.get(a)
        ok = own is not None and own.status in SOLVED and np.shape(own.pv) == np.shape(values)
        out[a] = np.asarray(own.pv if ok else values, dtype=float)  # type: ignore[union-attr]
    return out


def gamma_tolerance(settings: VerifySettings, status: str, objective: float, rho: np.ndarray) -> np.ndarray:
    """How far an honest solve's shared values may be from the coordinator's, per entry.

    The area's QP is strongly convex in every shared entry i with modulus at least rho_i (the ADMM
    term rho/2 (x - tau)^2), so a solve whose objective is within the solver's gap ``g`` of the optimum
    has |x_i - x*_i| <= sqrt(2 g / rho_i); two such solves differ by at most twice that. ``g`` is the
    gap tolerance times max(1, |objective|) (the reduced tolerance when the coordinator's own solve
    stopped "AlmostSolved"). ``audit_gamma_tol`` set in ``[verify]`` replaces this.
    """
    if settings.audit_gamma_tol is not None:
        return np.full(len(rho), settings.audit_gamma_tol)
    gap = (settings.solver_gap_tol if status == "Solved" else settings.solver_gap_tol_reduced) \
        * max(1.0, abs(objective) if math.isfinite(objective) else 1.0)
    with np.errstate(divide="ignore"):
        return 2.0 * np.sqrt(2.0 * gap / np.asarray(rho, dtype=float))


#: (final setpoints per area: p_kw of every PV phase, then q_kvar, pinned order;
#:  per area the broadcast its last used update answered) -> recomputation
Recompute = Callable[[Mapping[int, np.ndarray], Mapping[int, Broadcast]], Recomputation]


@dataclass(frozen=True)
class Verifier:
    """What the coordinator machine checks against (``limits`` per area; ``recompute`` for the end)."""

    limits: Mapping[int, AreaLimits] = field(default_factory=dict)
    recompute: Recompute | None = None
    settings: VerifySettings = VerifySettings()


def _fmt(x: float) -> str:
    return f"{x:.6g}"


def timing_ok(msg: LocalUpdate) -> bool:
    """Whether the agent's stamps can serve as a delay sample (finite, Tlo >= 0)."""
    return all(isinstance(v, float | int) and math.isfinite(v) for v in (msg.t2, msg.t3, msg.t_lo_s)) \
        and msg.t_lo_s >= 0.0


def check_update(msg: LocalUpdate, *, n_shared: int, n_pv: int, limits: AreaLimits | None) -> str | None:
    """None when the update is plausible, else one line saying what is wrong with it."""
    gamma = np.asarray(msg.gamma, dtype=float)
    if gamma.shape != (n_shared,):
        return f"gamma has shape {gamma.shape}, expected ({n_shared},)"
    bad = np.flatnonzero(~np.isfinite(gamma))
    if len(bad):
        return f"gamma[{bad[0]}] = {gamma[bad[0]]} is not finite"
    if not timing_ok(msg):
        return f"timing stamps t2={msg.t2!r} t3={msg.t3!r} t_lo_s={msg.t_lo_s!r} are not finite (Tlo >= 0)"
    if not math.isfinite(msg.objective):
        return f"objective {msg.objective!r} is not finite"
    pv = np.asarray(msg.pv, dtype=float)
    if pv.shape != (2 * n_pv,):
        return f"pv has {pv.size} values, expected {2 * n_pv} (p then q of {n_pv} PV phases)"
    bad = np.flatnonzero(~np.isfinite(pv))
    if len(bad):
        return f"pv[{bad[0]}] = {pv[bad[0]]} is not finite"
    if limits is None:
        return None
    out = np.flatnonzero((gamma < limits.shared_lo) | (gamma > limits.shared_hi))
    if len(out):
        i = out[0]
        return (f"gamma[{i}] = {_fmt(gamma[i])} outside its bounds "
                f"[{_fmt(limits.shared_lo[i])}, {_fmt(limits.shared_hi[i])}]")
    if not -limits.objective_tol <= msg.objective <= limits.objective_max + limits.objective_tol:
        return f"objective {_fmt(msg.objective)} outside [0, {_fmt(limits.objective_max)}]"
    p, q = pv[:n_pv], pv[n_pv:]
    tol = limits.pv_tol_kw + limits.pv_tol_rel * limits.pv_s_max_kva
    over = np.flatnonzero((p < -tol) | (p > limits.pv_p_max_kw + tol))
    if len(over):
        i = over[0]
        return f"PV phase {i}: p = {_fmt(p[i])} kW outside [0, {_fmt(limits.pv_p_max_kw[i])}] kW"
    over = np.flatnonzero(np.hypot(p, q) > limits.pv_s_max_kva + tol)
    if len(over):
        i = over[0]
        return (f"PV phase {i}: |p + jq| = {_fmt(float(np.hypot(p[i], q[i])))} kVA above its rating "
                f"{_fmt(limits.pv_s_max_kva[i])} kVA")
    return None


@dataclass(frozen=True)
class FinalReport:
    """The final check: the recomputed result and whether every agent's last used update agrees with it."""

    agrees: bool
    objective: float  # the power flow's total at the final setpoints
    v_min_pu: float
    v_max_pu: float
    objective_by_area: Mapping[int, float]
    audit_diff_by_area: Mapping[int, Mapping[str, float]]  # gamma, objective, pv: reported - own solve
    flow_objective_diff: float  # agents' total objective - the power flow's (ADMM accuracy, not gated)
    flow_shared_diff: float  # max |gamma - the power flow's shared values| (the same)
    disagreeing: tuple[int, ...]
    message: str = ""
    #: per area the setpoints the power flow was computed at: the coordinator's own solve's (what is sent)
    setpoints: Mapping[int, np.ndarray] = field(default_factory=dict)

    def as_dict(self) -> dict[str, object]:
        return {
            "agrees": self.agrees,
            "objective": self.objective,
            "v_min_pu": self.v_min_pu,
            "v_max_pu": self.v_max_pu,
            "disagreeing_areas": list(self.disagreeing),
            "audit": {str(a): dict(d) for a, d in sorted(self.audit_diff_by_area.items())},
            "flow_objective_diff": self.flow_objective_diff,
            "flow_shared_diff": self.flow_shared_diff,
            "message": self.message,
        }


def _max_abs(x: np.ndarray, y: np.ndarray) -> float:
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    if x.shape != y.shape:
        return math.inf
    return float(np.max(np.abs(x - y))) if x.size else 0.0


FALLBACK_GAMMA_TOL = 1e-4  # the audit's gamma tolerance where an area's rho is not known


def _area_rho(broadcast: Broadcast | None, limits: AreaLimits | None, n: int) -> np.ndarray:
    """Per shared entry the rho of the broadcast the update answered (its per-entry rho, or the payload's)."""
    if broadcast is not None and len(broadcast.rho) == n:
        return np.asarray(broadcast.rho, dtype=float)
    return np.full(n, limits.rho if limits is not None else 0.0)


def _audit_area(own: AreaAudit, reported_gamma: np.ndarray, reported_objective: float,
                reported_pv: np.ndarray, broadcast: Broadcast | None, settings: VerifySettings,
                limits: AreaLimits | None) -> tuple[dict[str, float], list[str]]:
    """The differences of one area's report from the coordinator's own solve, and why they are too large."""
    gamma = np.asarray(reported_gamma, dtype=float)
    d = {"gamma": _max_abs(gamma, own.gamma), "objective": float(reported_objective - own.objective),
         "pv": _max_abs(reported_pv, own.pv)}
    rho = _area_rho(broadcast, limits, len(own.gamma))
    gamma_tol = np.where(rho > 0, gamma_tolerance(settings, own.status, own.objective, np.maximum(rho, 1e-300)),
                         FALLBACK_GAMMA_TOL if settings.audit_gamma_tol is None else settings.audit_gamma_tol)
    d["gamma_tol"] = float(np.min(gamma_tol)) if len(gamma_tol) else 0.0
    rating = limits.pv_s_max_kva if limits is not None else np.zeros(0)
    pv_tol = settings.audit_pv_tol_kw + settings.audit_pv_tol_rel * (np.concatenate([rating, rating])
                                                                     if len(rating) else 0.0)
    pv_off = np.abs(np.asarray(reported_pv, dtype=float) - np.asarray(own.pv, dtype=float)) \
        if np.shape(reported_pv) == np.shape(own.pv) else np.array([np.inf])
    why = []
    gamma_off = np.abs(gamma - own.gamma) if gamma.shape == own.gamma.shape else np.array([np.inf])
    if not np.all(gamma_off <= gamma_tol):
        i = int(np.argmax(gamma_off - gamma_tol)) if gamma_off.shape == gamma_tol.shape else 0
        tol = gamma_tol[i] if len(gamma_tol) else 0.0
        why.append(f"gamma off by {_fmt(d['gamma'])} (entry {i}: tolerance {_fmt(tol)})")
    if not abs(d["objective"]) <= settings.audit_objective_tol * (1.0 + abs(own.objective)):
        why.append(f"objective {_fmt(reported_objective)}, own solve {_fmt(own.objective)}")
    if not np.all(pv_off <= pv_tol):
        why.append(f"PV setpoints off by up to {_fmt(d['pv'])} kW")
    return d, why


def final_check(
    recompute: Recompute,
    setpoints: Mapping[int, np.ndarray],
    inputs: Mapping[int, Broadcast],
    reported_objective: Mapping[int, float],
    gammas: Mapping[int, np.ndarray],
    index: Mapping[int, np.ndarray],
    settings: VerifySettings,
    limits: Mapping[int, AreaLimits] | None = None,
) -> FinalReport:
    """Recompute at the end and compare with every area's last used update (objective, gamma, setpoints).

    ``gammas``, ``reported_objective`` and ``setpoints``: what each area's last used update reported. The
    power flow is computed at the coordinator's own setpoints (``own_setpoints``), which the report
    carries: those are the ones sent and written, never the agents' own.
    """
    r = recompute(setpoints, inputs)
    total = float(sum(r.objective_by_area.values()))
    diffs: dict[int, dict[str, float]] = {}
    bad: list[int] = []
    parts: list[str] = []
    for a in sorted(index):
        own = r.audit.get(a)
        if own is None or own.status not in SOLVED_STATUSES:
            bad.append(a)
            parts.append(f"area {a}: the coordinator's own solve gave {own.status if own else 'nothing'}")
            continue
        diffs[a], why = _audit_area(own, gammas[a], reported_objective[a], setpoints[a], inputs.get(a),
                                    settings, limits.get(a) if limits is not None else None)
        if why:
            bad.append(a)
            parts.append(f"area {a}: " + ", ".join(why))
    message = ""
    if bad:
        message = ("the agents' last updates disagree with the coordinator's own solves of the same problems: "
                   + "; ".join(parts))
    flow_obj = float(sum(reported_objective[a] for a in index)) - total
    flow_shared = max((_max_abs(gammas[a], r.shared[idx]) for a, idx in index.items() if len(idx)), default=0.0)
    return FinalReport(not bad, total, r.v_min_pu, r.v_max_pu, dict(r.objective_by_area), diffs, flow_obj,
                       flow_shared, tuple(bad), message, setpoints=dict(r.setpoints))


MAX_CLAIMED_DROPS = 10**9  # a SetpointsAck's drop count above this is reported as this (and flagged)


def claimed_drops(drops: tuple[tuple[str, int], ...]) -> tuple[dict[str, int], bool]:
    """An agent's own drop counters from its SetpointsAck, as a claim: each count clamped to
    0..``MAX_CLAIMED_DROPS`` (the wire already bounds the reasons); and whether any was clamped."""
    out: dict[str, int] = {}
    clamped = False
    for reason, n in drops:
        value = min(max(int(n), 0), MAX_CLAIMED_DROPS)
        clamped = clamped or value != n
        out[str(reason)] = value
    return out, clamped
