"""Nominal voltage angles of every node, from the source through the branches' couplings.

The source's phases a, b, c sit at 0, -120 and +120 degrees. A line, switch, regulator or uncoupled
transformer passes each phase's angle on unchanged; a transformer with a ``coupling`` matrix N gives
its to-side phase s the angle of ``sum_k N[s][k] exp(j theta_k)`` over its from-side phases k. So a
delta-wye transformer shifts its secondary by 30 degrees, and the two 120 V legs of a split-phase
(centre-tapped) secondary sit 180 degrees apart. The linear model needs these angles (only their
differences within a bus and across a coupling matter); see docs/model.md.
"""

from __future__ import annotations

import cmath
import math

import numpy as np

from extods.feeder.model import PHASE_INDEX, Branch, Feeder

Node = tuple[str, str]
STANDARD_ANGLES_RAD: dict[str, float] = {"a": 0.0, "b": -2.0 * math.pi / 3.0, "c": 2.0 * math.pi / 3.0}


def coupled_phasors(br: Branch, from_angles: dict[str, float]) -> dict[str, complex]:
    """U_s = sum_k N[s][k] exp(j theta_k): the ideal to-side voltage of each phase at nominal from-side voltage."""
    assert br.coupling is not None
    from_phases = br.phases_from()
    return {
        s: sum((n * cmath.exp(1j * from_angles[k]) for n, k in zip(row, from_phases, strict=True)), 0j)
        for s, row in zip(br.phases, br.coupling, strict=True)
    }


def nominal_angles(feeder: Feeder) -> dict[Node, float]:
    """The nominal angle (radians) of every (bus, phase) node, propagated from the source over closed branches.

    A bus that no closed branch reaches keeps the standard angles.
    """
    angles: dict[Node, float] = {
        (b.name, p): STANDARD_ANGLES_RAD[p] for b in feeder.buses for p in b.phases
    }
    children: dict[str, list[Branch]] = {}
    for br in feeder.branches:
        if br.closed:
            children.setdefault(br.from_bus, []).append(br)
    stack = [feeder.source.bus]
    seen = {feeder.source.bus}
    while stack:
        bus = stack.pop()
        for br in children.get(bus, []):
            if br.to_bus in seen:
                continue
            seen.add(br.to_bus)
            if br.coupling is not None:
                from_angles = {k: angles[(bus, k)] for k in br.phases_from()}
                for s, u in coupled_phasors(br, from_angles).items():
                    angles[(br.to_bus, s)] = cmath.phase(u) if abs(u) > 1e-12 else STANDARD_ANGLES_RAD[s]
            else:
                for p in br.phases:
                    angles[(br.to_bus, p)] = angles[(bus, p)]
            stack.append(br.to_bus)
    return angles


def leg_voltage_pu(theta_x: float, theta_y: float) -> float:
    """|V_x - V_y| at 1 pu on both nodes: sqrt3 for a delta leg, 2 for the 240 V leg of a split-phase bus."""
    return abs(cmath.exp(1j * theta_x) - cmath.exp(1j * theta_y))


def is_floating(br: Branch) -> bool:
    """A coupled transformer whose to side has no zero-sequence path (delta or ungrounded wye secondary).

    The importer's pseudo-inverse leaves such a branch's coupling and impedance blind to a common voltage
    on all its to-phases: its columns of N and rows of Z sum to zero.
    """
    if br.coupling is None or len(br.phases) < 2:
        return False
    n = np.asarray(br.coupling, dtype=float)
    idx = [PHASE_INDEX[p] for p in br.phases]
    z = (np.asarray(br.r_ohm) + 1j * np.asarray(br.x_ohm))[np.ix_(idx, idx)]
    n_ok = np.abs(n.sum(axis=0)).max() <= 1e-6 * max(np.abs(n).max(), 1e-12)
    z_ok = np.abs(z.sum(axis=1)).max() <= 1e-6 * max(np.abs(z).max(), 1e-12)
    return bool(n_ok and z_ok)
