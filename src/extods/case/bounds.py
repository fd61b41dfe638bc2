"""What the coordinator checks the agents against, built from its own copy of the case.

``protocol/`` holds no power-system code, so the bounds of every area's updates and the power flow
at the final setpoints are built here, from the feeder and the partition, and handed to the machine
as plain arrays and a callable (``extods.protocol.verify.Verifier``). The simulator and the live
runtime both call ``build_verifier``.

Bounds (docs/protocol.md, "What the coordinator verifies"): only what an honest agent's QP
guarantees at every iteration, so that no honest update is ever dropped (a run that does not converge,
e.g. a static threshold below the slowest area's delay, keeps its iterates as before):

- shared voltages the area owns (w = |V|^2 at the root of a downstream area: the QP keeps them in the
  band): inside the band widened by ``v_margin_pu`` on each side;
- tie flows at the root of a leaf area (its whole consumption: loads less PV, the QP bounds the PV):
  within ``(1 + flow_margin)`` times what the area can draw or inject (the sum of |S| of its loads, its
  PV ratings and its capacitor ratings), plus ``flow_floor_kw``;
- every other shared entry (ghost voltages, flows the area's QP leaves free): within +-``free_limit``
  (pu, pu^2), an overflow guard only. While ADMM diverges an honest agent's free copies leave every
  physical bound (measured: 6.5e3 pu at a static threshold of 0.1 s under the cover cycle), so a
  physical bound there would drop honest updates; a plausible lie in them that still reaches
  consensus is caught by the final audit;
- objective: 0 .. (the area's own nodes) x max((v_min^2 - 1)^2, (v_max^2 - 1)^2), the most the QP
  can reach inside the band (the paper's objective; every other objective is bounded below by 0 only:
  its losses grow with free tie flows and a soft band's penalty with the violation);
- with ``[opf] band = "soft"`` an area's own shared voltages get the overflow guard only (the band is
  a penalty, not a bound);
- PV setpoints: 0 <= p <= p_avail and p^2 + q^2 <= s^2 per PV phase, up to ``pv_tol_kw`` plus
  ``pv_tol_rel`` of the phase's rating (the solver's error grows with the size of the data: 0.56 % of
  a rating measured in a diverging run).

At the end, ``FinalRecompute`` gives the power flow at the final setpoints and every area's problem
solved again by the coordinator (the audit that decides "converged").
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import TYPE_CHECKING

import numpy as np

from extods.area.worker import AreaWorker
from extods.model.lindist import powerflow_state
from extods.model.objective import objective_by_area
from extods.protocol.area_config import decode_payload
from extods.protocol.verify import (
    AreaAudit,
    AreaLimits,
    Recomputation,
    Verifier,
    VerifySettings,
    own_setpoints,
)
from extods.wire.messages import Broadcast

if TYPE_CHECKING:
    from extods.case.config import VerifySection
    from extods.case.prepared import PreparedCase


def _rating_kva(case: PreparedCase, buses: set[str]) -> float:
    """What these buses can draw or inject at most (kVA, all phases): loads, PV ratings, capacitors."""
    feeder = case.feeder
    total = sum(float(sum(abs(complex(p, q)) for p, q in zip(x.kw, x.kvar, strict=True)))
                for x in feeder.loads if x.bus in buses)
    total += sum(pv.kva_rating for pv in feeder.pvs if pv.bus in buses)
    total += sum(float(sum(abs(k) for k in c.kvar)) for c in feeder.capacitors if c.bus in buses)
    return total


def area_limits(case: PreparedCase, section: VerifySection) -> dict[int, AreaLimits]:
    """The physical bounds of every area's updates."""
    feeder = case.feeder
    lim = case.limits
    s_base_kw = feeder.s_base_mva * 1000.0
    w_lo = max(0.0, lim.v_min_pu - section.v_margin_pu) ** 2
    w_hi = (lim.v_max_pu + section.v_margin_pu) ** 2
    per_node = max((lim.v_min_pu**2 - 1.0) ** 2, (lim.v_max_pu**2 - 1.0) ** 2)
    paper = case.objective.is_paper  # other objectives: no finite bound an honest QP keeps (costs, slacks)
    soft = case.objective.soft  # a soft band lets an honest area's own voltages leave the band
    pv_by_name = {pv.name: pv for pv in feeder.pvs}
    out: dict[int, AreaLimits] = {}
    for a, idx in case.index.items():
        spec = case.specs[a]
        owned = set(spec.buses)
        leaf = not spec.ghost_ties
        flow_bound = ((1.0 + section.flow_margin) * _rating_kva(case, owned) + section.flow_floor_kw) / s_base_kw
        lo = np.full(len(idx), -section.free_limit)
        hi = np.full(len(idx), section.free_limit)
        for i, j in enumerate(idx):
            key = case.shared_keys[j]
            if key.bus not in owned:
                continue  # a ghost copy: free in this area's QP
            if key.quantity == "w":
                if not soft:
                    lo[i], hi[i] = w_lo, w_hi
            elif leaf:  # the root tie's flow is the leaf area's own balance
                lo[i], hi[i] = -flow_bound, flow_bound
        nodes = sum(len(feeder.bus(b).phases) for b in case.specs[a].buses)
        p_max, s_max = [], []
        for name, _phase in case.pv_phases[a]:
            pv = pv_by_name[name]
            n = len(pv.phases)
            p_max.append(pv.kw_available / n)
            s_max.append(pv.kva_rating / n)
        out[a] = AreaLimits(
            shared_lo=lo,
            shared_hi=hi,
            objective_max=nodes * per_node if paper else math.inf,
            pv_p_max_kw=np.asarray(p_max, dtype=float),
            pv_s_max_kva=np.asarray(s_max, dtype=float),
            pv_tol_kw=section.pv_tol_kw,
            pv_tol_rel=section.pv_tol_rel,
            rho=decode_payload(case.payloads[a]).rho,
        )
    return out


def pv_output_of(case: PreparedCase, setpoints: Mapping[int, np.ndarray]) -> dict[tuple[str, str], tuple[float, float]]:
    """The PV (p, q) per (PV name, phase) from every area's setpoints (its p's, then its q's, in the order
    of ``case.pv_phases``); an area whose setpoints do not have that length gives none."""
    pv_output: dict[tuple[str, str], tuple[float, float]] = {}
    for a, values in setpoints.items():
        phases = case.pv_phases[a]
        n = len(phases)
        if len(values) == 2 * n:
            for i, key in enumerate(phases):
                pv_output[key] = (float(values[i]), float(values[n + i]))
    return pv_output


def audit_area(worker: AreaWorker, broadcast: Broadcast) -> AreaAudit:
    """The coordinator's own solve of an area's problem at a broadcast: the same data the agent got,
    the broadcast's per-entry rho included."""
    rho = np.asarray(broadcast.rho, dtype=float) if len(broadcast.rho) else None
    out = worker.solve(np.asarray(broadcast.tau, dtype=float), np.asarray(broadcast.lam, dtype=float), rho)
    return AreaAudit(out.solution.gamma, out.solution.objective, out.pv, out.solution.status)


class FinalRecompute:
    """The coordinator's own computation at the end of a run (``extods.protocol.verify.Recompute``).

    The whole feeder's LinDist3Flow power flow at the final setpoints, and every area's problem built
    from the very configuration payload its agent received, with the agent's own code
    (``AreaWorker``), solved at the (tau, lambda) of the update the coordinator used last.
    """

    def __init__(self, case: PreparedCase) -> None:
        self.case = case

    def __call__(self, setpoints: Mapping[int, np.ndarray], inputs: Mapping[int, Broadcast]) -> Recomputation:
        case = self.case
        audit: dict[int, AreaAudit] = {}
        for a, broadcast in inputs.items():
            worker = AreaWorker()
            error = worker.build(case.payloads[a])
            if error is not None:
                audit[a] = AreaAudit(np.zeros(0), float("nan"), np.zeros(0), f"BuildFailed: {error}")
                continue
            audit[a] = audit_area(worker, broadcast)
        setpoints = own_setpoints(setpoints, audit)  # the power flow at what the coordinator sends
        model, x = powerflow_state(case.feeder, pv_output_of(case, setpoints), losses=case.losses)
        w = x[: model.n_nodes]
        lim = case.limits
        objective = objective_by_area(model, x, case.partition.bus_area, case.index, case.objective, lim.v_min_pu,
                                      lim.v_max_pu)
        shared = x[[model.quantity_index(k.quantity, k.branch, k.bus, k.phase) for k in case.shared_keys]]
        v = np.sqrt(np.maximum(w, 0.0))
        return Recomputation(objective, shared, float(v.min()), float(v.max()), audit, setpoints)
        audit: dict[int, AreaAudit] = {}


def build_verifier(case: PreparedCase) -> Verifier:
    """The checks of a prepared case, with the tolerances of its config's ``[verify]``."""
    section = case.config.verify
    settings = VerifySettings(
        implausible_limit=section.implausible_limit,
        audit_gamma_tol=section.audit_gamma_tol,
        audit_objective_tol=section.audit_objective_tol,
        audit_pv_tol_kw=section.audit_pv_tol_kw,
        audit_pv_tol_rel=section.audit_pv_tol_rel,
    )
    return Verifier(limits=area_limits(case, section), recompute=FinalRecompute(case), settings=settings)
