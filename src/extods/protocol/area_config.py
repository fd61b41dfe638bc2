"""The area configuration payload's wire form: its keys, version and decoding, with no power-system code.

The payload is a msgpack map (docs/protocol.md lists its keys). It carries the area's own part of
the feeder (its buses, the ghost buses at the far end of its outgoing ties, the upstream end of its
incoming tie), the tie names, the ordered shared keys, rho and the voltage limits, and the area's QP
in a standard form (``extods.protocol.area_qp``): an agent in another language needs only that and
a QP solver. Building a payload from a feeder and building the area's QP from a decoded one are the
model's business (``extods.area.payload``); this module only reads and checks the map, so that the
protocol package imports nothing of ``extods.model`` or ``extods.feeder``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from extods.protocol.area_qp import StandardQP, read_qp_section
from extods.protocol.packing import unpack_versioned_map

PAYLOAD_VERSION = 2


@dataclass(frozen=True)
class AreaSpec:
    """The coordinator-side description of one area, independent of how it was partitioned."""

    area: int
    buses: tuple[str, ...]
    ghost_ties: tuple[str, ...]
    root_tie: str | None
    shared_keys: tuple[tuple[str, str, str, str], ...]


def losses_and_nominal(body: dict[str, Any]) -> tuple[dict, tuple[dict, dict] | None]:
    """The ``losses`` and ``nominal`` model inputs of a payload body (the agent's reading of them)."""
    losses = {
        (str(br), str(ph)): (complex(float(p), float(q)), float(d)) for br, ph, p, q, d in body.get("losses", [])
    }
    nominal = None if "phasors" not in body else (
        {(str(bus), str(ph)): complex(float(re), float(im)) for bus, ph, re, im in body["phasors"]},
        {str(br): complex(float(re), float(im)) for br, re, im in body.get("neutral_shifts", [])},
    )
    return losses, nominal


@dataclass(frozen=True)
class AreaPayload:
    """A decoded configuration payload; ``feeder`` is still the JSON map (validated by the model side)."""

    area: int
    feeder: Any
    buses: tuple[str, ...]
    ghost_ties: tuple[str, ...]
    root_tie: str | None
    shared_keys: tuple[tuple[str, str, str, str], ...]
    rho: float
    v_min_pu: float
    v_max_pu: float
    qp: StandardQP
    losses: dict[tuple[str, str], tuple[complex, float]] | None = None
    #: the whole feeder's nominal phasors of the area's nodes and the neutral shifts of its floating branches
    nominal: tuple[dict[tuple[str, str], complex], dict[str, complex]] | None = None
    pv_phases: tuple[tuple[str, str], ...] = ()
    #: what the QP minimises (``name``, ``band``, ``weights``; docs/protocol.md); None: the paper's sum (w - 1)^2
    objective: dict[str, Any] | None = None


def payload_error(exc: BaseException) -> ValueError:
    """The one-line error of a missing or malformed payload field."""
    return ValueError(f"area configuration field {exc} is missing or malformed")


def _objective_map(value: Any) -> dict[str, Any] | None:
    if value is None:
        return None
    if not isinstance(value, dict):
        raise ValueError("objective must be a map")
    return dict(value)


def decode_payload(payload: bytes) -> AreaPayload:
    """Decode a configuration payload; raises ValueError with one line on anything unexpected."""
    body = unpack_versioned_map(payload, "area configuration", "payload_version", PAYLOAD_VERSION)
    try:
        keys: Sequence[Sequence[str]] = body["shared_keys"]
        losses, nominal = losses_and_nominal(body)
        return AreaPayload(
            area=int(body["area"]),
            feeder=body["feeder"],
            buses=tuple(body["buses"]),
            ghost_ties=tuple(body["ghost_ties"]),
            root_tie=body["root_tie"],
            shared_keys=tuple((str(a), str(b), str(c), str(d)) for a, b, c, d in keys),
            rho=float(body["rho"]),
            v_min_pu=float(body["v_min_pu"]),
            v_max_pu=float(body["v_max_pu"]),
            qp=read_qp_section(body["qp"]),
            losses=losses,
            nominal=nominal,
            pv_phases=tuple((str(pv), str(ph)) for pv, ph in body["pv_phases"]),
            objective=_objective_map(body.get("objective")),
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise payload_error(exc) from None
