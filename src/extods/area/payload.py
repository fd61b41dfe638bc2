"""An area's configuration payload on the model side: built from the feeder, turned into the area's QP.

The wire form (keys, version, decoding) is ``extods.protocol.area_config``, which knows nothing of
the power-system model. Here the coordinator builds the payload from the whole feeder and an
``AreaSpec`` (its part of the feeder, the loss terms, the standard-form QP it expects), and the
project's agent rebuilds the QP from the feeder data in a received payload and refuses a
configuration whose QP differs from its own. It needs no partitioning code, no OpenDSS and no cvxpy.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, TypeVar

import msgpack

from extods.errors import ExtodsError
from extods.feeder.model import Feeder, Load, PVUnit, Source
from extods.model.lindist import LossTerms, build_model, loss_terms, nominal_phasors
from extods.model.objective import Objective
from extods.model.qp import VoltageLimits, opf_qp
from extods.protocol.area_config import (
    PAYLOAD_VERSION,
    AreaPayload,
    AreaSpec,
    decode_payload,
    losses_and_nominal,
    payload_error,
)
from extods.protocol.area_qp import compare_qp, qp_section, standard_qp

T = TypeVar("T", Load, PVUnit)
#: left out of the payload's feeder: the version-3 fields (never set in an area's part), a PV unit's pf (only the
#: power flow's ``--pv model`` reads it) and format_version
#: (the reader's default holds every other field), so an agent that predates load shapes reads it too
_V3_FIELDS: Any = {
    "format_version": True,
    "loadshapes": True,
    "loads": {"__all__": {"daily", "yearly", "duty"}},
    "pvs": {"__all__": {"daily", "yearly", "duty", "pf"}},
}


def subfeeder(feeder: Feeder, spec: AreaSpec) -> Feeder:
    """The part of ``feeder`` the area models (its source: the feeder's, or the upstream tie end)."""
    owned = set(spec.buses)
    by_name = {b.name: b for b in feeder.branches}
    ties = [by_name[t] for t in spec.ghost_ties]
    extra = {t.to_bus for t in ties}
    root_tie = by_name[spec.root_tie] if spec.root_tie else None
    if root_tie is not None:
        extra.add(root_tie.from_bus)
    keep = owned | extra
    branches = [b for b in feeder.branches if b.closed and b.from_bus in owned and b.to_bus in owned]
    branches += ties + ([root_tie] if root_tie is not None else [])
    source = feeder.source if feeder.source.bus in owned else Source(bus=root_tie.from_bus)  # type: ignore[union-attr]
    return Feeder(
        name=f"{feeder.name}-area{spec.area}",
        s_base_mva=feeder.s_base_mva,
        source=source,
        buses=[b for b in feeder.buses if b.name in keep],
        branches=branches,
        loads=[_unshaped(x) for x in feeder.loads if x.bus in owned],
        capacitors=[x for x in feeder.capacitors if x.bus in owned],
        pvs=[_unshaped(x) for x in feeder.pvs if x.bus in owned],
        reactors=[x for x in feeder.reactors if x.bus in owned],
    )


def _unshaped(el: T) -> T:
    """The element without its load-shape references: an area models one snapshot (a period's values come
    in the period data), so the payload carries no load shapes."""
    if el.daily is None and el.yearly is None and el.duty is None:
        return el
    return el.model_copy(update={"daily": None, "yearly": None, "duty": None})


def build_payload(feeder: Feeder, spec: AreaSpec, *, rho: float, limits: VoltageLimits,
                  pv_phases: Sequence[tuple[str, str]] | None = None, losses: LossTerms | None = None,
                  objective: Objective | None = None) -> bytes:
    """The msgpack payload of area ``spec.area``'s configuration message.

    ``losses`` carries the whole feeder's base-case loss terms of the area's branches (the agent holds
    only its part of the feeder and could not compute them): ``[branch, phase, p, q, dv2]`` rows in pu;
    The ``losses`` argument gives the terms as the caller computed them once (default: ``loss_terms(feeder)``).
    ``pv_phases`` pins the PV-phase order of LocalUpdate.pv and FinalSetpoints (default: the feeder's
    ``pv_phase_order`` of the area's buses); the agent refuses a configuration its model disagrees with.
    """
    from extods.model.area import shared_local_index  # imports clarabel: only when a payload is built

    pinned = feeder.pv_phase_order(spec.buses) if pv_phases is None else tuple(pv_phases)
    sub = subfeeder(feeder, spec)
    names = {b.name for b in sub.branches}
    terms = loss_terms(feeder) if losses is None else losses
    loss_rows = [[br, ph, v[0].real, v[0].imag, v[1]] for (br, ph), v in terms.items() if br in names]
    phasors, shifts = nominal_phasors(feeder)
    sub_nodes = {(b.name, p) for b in sub.buses for p in b.phases}
    extra: dict[str, Any] = {}
    if any(b.coupling is not None for b in feeder.branches):
        # only a feeder with coupled transformers has angles an area's part cannot work out on its own
        extra["phasors"] = [[bus, ph, v.real, v.imag] for (bus, ph), v in phasors.items() if (bus, ph) in sub_nodes]
        extra["neutral_shifts"] = [[br, v.real, v.imag] for br, v in shifts.items() if br in names]
    body: dict[str, Any] = {
        "payload_version": PAYLOAD_VERSION,
        "area": spec.area,
        "feeder": sub.model_dump(mode="json", exclude=_V3_FIELDS),
        "losses": loss_rows,
        "buses": list(spec.buses),
        "ghost_ties": list(spec.ghost_ties),
        "root_tie": spec.root_tie,
        "shared_keys": [list(k) for k in spec.shared_keys],
        "rho": float(rho),
        "v_min_pu": limits.v_min_pu,
        "v_max_pu": limits.v_max_pu,
        "pv_phases": [[pv, ph] for pv, ph in pinned],
        **extra,
    }
    if objective is not None and not objective.is_paper:
        body["objective"] = objective.as_wire()
    # the QP exactly as the agent will build it: from the same fields, read back the way it reads them
    losses_in, nominal_in = losses_and_nominal(body)
    model = build_model(sub, buses=spec.buses, ghost_ties=spec.ghost_ties, root_tie=spec.root_tie,
                        losses=losses_in, nominal=nominal_in)
    qp = opf_qp(model, limits, objective)
    body["qp"] = qp_section(standard_qp(model, qp, shared_local_index(model, spec.shared_keys)))
    return msgpack.packb(body, use_bin_type=True)


@dataclass(frozen=True)
class AreaConfig:
    """The agent-side view of a received configuration: the decoded wire payload and its validated feeder."""

    payload: AreaPayload
    feeder: Feeder

    @property
    def limits(self) -> VoltageLimits:
        return VoltageLimits(self.payload.v_min_pu, self.payload.v_max_pu)

    @property
    def objective(self) -> Objective:
        """What the area's QP minimises (the payload's ``objective``; absent: the paper's)."""
        return Objective.from_wire(self.payload.objective)


def parse_payload(payload: bytes) -> AreaConfig:
    """Decode a configuration payload and validate its feeder; ValueError with one line on anything unexpected."""
    raw = decode_payload(payload)
    try:
        feeder = Feeder.model_validate(raw.feeder)
        config = AreaConfig(payload=raw, feeder=feeder)
        config.objective  # noqa: B018 (a malformed objective map is refused here, in one line)
    except (KeyError, TypeError, ValueError) as exc:
        raise payload_error(exc) from None
    return config


class QPMismatch(ExtodsError, ValueError):
    """The configuration's standard-form QP is not the one this agent's model builds from its data."""


def build_problem(config: AreaConfig):  # -> AreaProblem (imported lazily: clarabel loads on demand)
    """The prepared local QP of a received configuration; QPMismatch if it is not the payload's QP."""
    from extods.model.area import AreaProblem

    raw = config.payload
    problem = AreaProblem(
        config.feeder,
        buses=raw.buses,
        ghost_ties=raw.ghost_ties,
        root_tie=raw.root_tie,
        shared_keys=raw.shared_keys,
        rho=raw.rho,
        limits=config.limits,
        losses=raw.losses,
        nominal=raw.nominal,
        pv_order=raw.pv_phases,
        objective=config.objective,
    )
    field = compare_qp(standard_qp(problem.model, problem.base_qp, problem.shared_index), raw.qp)
    if field is not None:
        raise QPMismatch(f"area {raw.area}: the QP in the configuration differs from this agent's own model "
                         f"(field {field}); refusing it (do the coordinator and agent versions differ?)")
    return problem
