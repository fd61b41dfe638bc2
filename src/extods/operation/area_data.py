"""Each area's QP data for one operating period, built on the coordinator from that period's feeder.

A period changes the feeder's loads and PV availability (``extods.operation.profiles.apply_inputs``).
The area's model for the new feeder is built the way its configuration was (``build_payload``: its
part of the feeder, the whole feeder's base-case loss terms, now for that period's loads) and its
right-hand sides are compared with the configuration's: the differences travel as ``PeriodData``.
The matrix A_eq is the configuration's for every period (no rebuild on either side): a constant
current or constant impedance load has a voltage-dependent part (``LOAD_W_SPLIT``) whose coefficient
scales with the load, so the change of that part is moved into b at w = 1 (the linearisation point
of LinDist3Flow): ``b = b_p - (A_p - A_0) 1_w``; the AC check at the end of each period (and the AC
correction, ``[operation] ac_correction``) sees what that leaves.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from extods.area.payload import subfeeder
from extods.feeder.model import Feeder
from extods.model.area import shared_local_index
from extods.model.lindist import LinDistModel, LossTerms, Node, build_model, loss_terms, nominal_phasors
from extods.model.objective import Objective
from extods.model.qp import VoltageLimits, opf_qp
from extods.protocol.area_config import AreaSpec, decode_payload
from extods.protocol.area_qp import StandardQP, standard_qp
from extods.protocol.period_data import PeriodData, diff_period


def fold_into_b(model_a: sp.spmatrix, model_b: np.ndarray, base_a: sp.spmatrix, w_columns: np.ndarray,
                where: str) -> np.ndarray:
    """``b - (A - A_0) 1_w``: the period's b for the configuration's A_0 (see the module docstring)."""
    diff = sp.csr_matrix(model_a - base_a)
    diff.eliminate_zeros()
    if diff.nnz:
        cols = np.unique(diff.indices)
        stray = np.setdiff1d(cols, w_columns)
        if len(stray):
            raise ValueError(f"{where}: the period changes A_eq outside the voltage columns (column {stray[0]}): "
                             "its structure differs from the configuration's")
    ones = np.zeros(model_a.shape[1])
    ones[w_columns] = 1.0
    return np.asarray(model_b, dtype=float) - diff @ ones


def _sub_w_offset(w_offset: Mapping[Node, float] | None, model_nodes: set[Node]) -> dict[Node, float] | None:
    if not w_offset:
        return None
    return {n: float(v) for n, v in w_offset.items() if n in model_nodes}


def _build(feeder: Feeder, *, w_offset: Mapping[Node, float] | None = None, **kwargs) -> LinDistModel:
    """build_model, with the AC correction term when there is one (``w_offset``, the model's keyword)."""
    if w_offset:
        return build_model(feeder, w_offset=w_offset, **kwargs)  # type: ignore[call-arg]
    return build_model(feeder, **kwargs)


@dataclass
class _AreaBase:
    spec: AreaSpec
    qp: StandardQP  # the configuration's standard QP (what the agent holds)
    w_columns: np.ndarray


class PeriodDataBuilder:
    """The per-period data of every area of a prepared case (the coordinator's side of ``PeriodData``)."""

    def __init__(self, feeder: Feeder, specs: Mapping[int, AreaSpec], payloads: Mapping[int, bytes],
                 limits: VoltageLimits, objective: Objective | None = None) -> None:
        self.feeder = feeder
        self.limits = limits
        self.objective = objective  # the configuration's (a period's curtailment rows carry its availability)
        self.coupled = any(b.coupling is not None for b in feeder.branches)
        self.nominal = nominal_phasors(feeder) if self.coupled else None
        self.areas: dict[int, _AreaBase] = {}
        for a, spec in specs.items():
            qp = decode_payload(payloads[a]).qp
            w_cols = np.array([i for i, name in enumerate(qp.variables) if name.startswith("w/")], dtype=int)
            self.areas[a] = _AreaBase(spec, qp, w_cols)

    def area_qp(self, feeder: Feeder, area: int, *, losses: Mapping | None = None,
                w_offset: Mapping[Node, float] | None = None) -> StandardQP:
        """The standard QP area ``area`` would have with ``feeder`` as its configuration (the period's)."""
        spec = self.areas[area].spec
        sub = subfeeder(feeder, spec)
        names = {b.name for b in sub.branches}
        terms = loss_terms(feeder) if losses is None else losses
        nodes = {(b.name, p) for b in sub.buses for p in b.phases}
        nominal = None
        if self.nominal is not None:
            phasors, shifts = self.nominal
            nominal = ({n: v for n, v in phasors.items() if n in nodes},
                       {b: v for b, v in shifts.items() if b in names})
        model = _build(sub, buses=spec.buses, ghost_ties=spec.ghost_ties, root_tie=spec.root_tie,
                       losses={k: v for k, v in terms.items() if k[0] in names}, nominal=nominal,
                       w_offset=_sub_w_offset(w_offset, nodes))
        qp = opf_qp(model, self.limits, self.objective)
        return standard_qp(model, qp, shared_local_index(model, spec.shared_keys))

    def period_data(self, period: int, t_start_unix: float, period_s: float, feeder: Feeder, *,
                    w_offset: Mapping[Node, float] | None = None, losses: LossTerms | None = None
                    ) -> dict[int, PeriodData]:
        """Every area's PeriodData for the period whose feeder (loads, PV availability) is ``feeder``
        (``losses``: its base-case loss terms when the caller has them, else computed here)."""
        terms = loss_terms(feeder) if losses is None else losses
        out: dict[int, PeriodData] = {}
        for a, base in self.areas.items():
            qp = self.area_qp(feeder, a, losses=terms, w_offset=w_offset)
            if qp.variables != base.qp.variables:
                raise ValueError(f"period {period}, area {a}: the period's model has other variables than the "
                                 "configuration's (a feeder structure change needs a new configuration)")
            b = fold_into_b(qp.a_eq, qp.b_eq, base.qp.a_eq, base.w_columns, f"period {period}, area {a}")
            out[a] = diff_period(period, t_start_unix, period_s, base.qp, b_eq=b, lb=qp.lb, ub=qp.ub)
        return out
