"""The area configuration an agent receives: everything it needs to build its QP, and nothing more.

The payload is a msgpack map (docs/protocol.md lists its keys). It carries the area's own part of
the feeder (its buses, the ghost buses at the far end of its outgoing ties, the upstream end of its
incoming tie), the tie names, the ordered shared keys, rho and the voltage limits, and the area's QP
in a standard form (``extods.protocol.area_qp``): an agent in another language needs only that and
a QP solver. The project's agent rebuilds the QP from the feeder data and refuses a configuration
whose QP differs from its own. It needs no partitioning code, no OpenDSS and no cvxpy.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import msgpack

from extods.feeder.model import Feeder, Source
from extods.model.lindist import build_model
from extods.model.qp import VoltageLimits, opf_qp
from extods.protocol.area_qp import StandardQP, compare_qp, qp_section, read_qp_section, standard_qp

PAYLOAD_VERSION = 2


@dataclass(frozen=True)
class AreaSpec:
    """The coordinator-side description of one area, independent of how it was partitioned."""

    area: int
    buses: tuple[str, ...]
    ghost_ties: tuple[str, ...]
    root_tie: str | None
    shared_keys: tuple[tuple[str, str, str, str], ...]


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
        loads=[x for x in feeder.loads if x.bus in owned],
        capacitors=[x for x in feeder.capacitors if x.bus in owned],
        pvs=[x for x in feeder.pvs if x.bus in owned],
    )


def build_payload(feeder: Feeder, spec: AreaSpec, *, rho: float, limits: VoltageLimits,
                  pv_phases: Sequence[tuple[str, str]] | None = None) -> bytes:
    """The msgpack payload of area ``spec.area``'s configuration message.

    ``pv_phases`` pins the PV-phase order of LocalUpdate.pv and FinalSetpoints (default: the feeder's
    ``pv_phase_order`` of the area's buses); the agent refuses a configuration its model disagrees with.
    """
    from extods.model.area import shared_local_index  # imports clarabel: only when a payload is built

    pinned = feeder.pv_phase_order(spec.buses) if pv_phases is None else tuple(pv_phases)
    sub = subfeeder(feeder, spec)
    model = build_model(sub, buses=spec.buses, ghost_ties=spec.ghost_ties, root_tie=spec.root_tie)
    qp = standard_qp(model, opf_qp(model, limits), shared_local_index(model, spec.shared_keys))
    body: dict[str, Any] = {
        "payload_version": PAYLOAD_VERSION,
        "area": spec.area,
        "feeder": sub.model_dump(mode="json"),
        "buses": list(spec.buses),
        "ghost_ties": list(spec.ghost_ties),
        "root_tie": spec.root_tie,
        "shared_keys": [list(k) for k in spec.shared_keys],
        "rho": float(rho),
        "v_min_pu": limits.v_min_pu,
        "v_max_pu": limits.v_max_pu,
        "pv_phases": [[pv, ph] for pv, ph in pinned],
        "qp": qp_section(qp),
    }
    return msgpack.packb(body, use_bin_type=True)


@dataclass(frozen=True)
class AreaConfig:
    """The agent-side view of a received configuration."""

    area: int
    feeder: Feeder
    buses: tuple[str, ...]
    ghost_ties: tuple[str, ...]
    root_tie: str | None
    shared_keys: tuple[tuple[str, str, str, str], ...]
    rho: float
    limits: VoltageLimits
    qp: StandardQP
    pv_phases: tuple[tuple[str, str], ...] = ()


def parse_payload(payload: bytes) -> AreaConfig:
    """Decode a configuration payload; raises ValueError with one line on anything unexpected."""
    try:
        body = msgpack.unpackb(payload, raw=False)
    except Exception as exc:
        raise ValueError(f"area configuration is not msgpack: {exc}") from None
    if not isinstance(body, dict):
        raise ValueError("area configuration is not a map")
    if body.get("payload_version") != PAYLOAD_VERSION:
        raise ValueError(f"area configuration payload_version {body.get('payload_version')!r} is not {PAYLOAD_VERSION}")
    try:
        keys: Sequence[Sequence[str]] = body["shared_keys"]
        return AreaConfig(
            area=int(body["area"]),
            feeder=Feeder.model_validate(body["feeder"]),
            buses=tuple(body["buses"]),
            ghost_ties=tuple(body["ghost_ties"]),
            root_tie=body["root_tie"],
            shared_keys=tuple((str(a), str(b), str(c), str(d)) for a, b, c, d in keys),
            rho=float(body["rho"]),
            limits=VoltageLimits(float(body["v_min_pu"]), float(body["v_max_pu"])),
            qp=read_qp_section(body["qp"]),
            pv_phases=tuple((str(pv), str(ph)) for pv, ph in body["pv_phases"]),
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"area configuration field {exc} is missing or malformed") from None


class QPMismatch(ValueError):
    """The configuration's standard-form QP is not the one this agent's model builds from its data."""


def build_problem(config: AreaConfig):  # -> AreaProblem (imported lazily: clarabel loads on demand)
    """The prepared local QP of a received configuration; QPMismatch if it is not the payload's QP."""
    from extods.model.area import AreaProblem

    problem = AreaProblem(
        config.feeder,
        buses=config.buses,
        ghost_ties=config.ghost_ties,
        root_tie=config.root_tie,
        shared_keys=config.shared_keys,
        rho=config.rho,
        limits=config.limits,
        pv_order=config.pv_phases,
    )
    field = compare_qp(standard_qp(problem.model, problem.base_qp, problem.shared_index), config.qp)
    if field is not None:
        raise QPMismatch(f"area {config.area}: the QP in the configuration differs from this agent's own model "
                         f"(field {field}); refusing it (do the coordinator and agent versions differ?)")
    return problem
