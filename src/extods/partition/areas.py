"""Areas, tie lines and the consensus variables they share, built from a bus -> area assignment.

Conventions:

- Every bus is in exactly one area. Area 1 holds the source bus.
- A tie is a closed branch whose ends lie in different areas. It is oriented away from the source:
  ``from_bus`` is the end nearer the source (in ``from_area``), ``to_bus`` is the root of
  ``to_area``. Because the feeder is a tree and every area is connected, each area other than 1
  has exactly one incoming tie, so ``Partition.ties`` is ordered by ``to_area`` (2, 3, ..., n).
- Buses of an area are listed in BFS order from the source (the same as BFS from the area's root);
  PV units in feeder-file order.
- Shared (consensus) entries of a tie i->j: ``w`` of bus j, then ``P`` and ``Q`` of the branch, each
  on the tie's phases in a, b, c order. The global key order is tie by tie (in ``Partition.ties``
  order), within a tie w, P, Q, within a quantity by phase. ``SharedKey.bus`` is j for all three
  (P and Q are the flow on branch i->j into j). Both end areas of a tie hold all of its entries.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, Literal

import numpy as np

from extods.feeder.model import Feeder
from extods.partition.graph import FeederTree, PartitionError

Quantity = Literal["w", "P", "Q"]
QUANTITIES: tuple[Quantity, Quantity, Quantity] = ("w", "P", "Q")


@dataclass(frozen=True)
class Tie:
    """A closed branch between two areas, oriented away from the source."""

    branch: str
    from_bus: str
    to_bus: str
    from_area: int
    to_area: int
    phases: tuple[str, ...]

    def to_json(self) -> dict[str, Any]:
        return {
            "branch": self.branch,
            "from_bus": self.from_bus,
            "to_bus": self.to_bus,
            "from_area": self.from_area,
            "to_area": self.to_area,
            "phases": list(self.phases),
        }


@dataclass(frozen=True)
class Area:
    """One area: its buses (BFS order), root bus (nearest the source), PV units and tie lines."""

    area: int
    buses: tuple[str, ...]
    root_bus: str
    pvs: tuple[str, ...]
    ties_in: tuple[Tie, ...]
    ties_out: tuple[Tie, ...]

    @property
    def ties(self) -> tuple[Tie, ...]:
        """Every tie touching this area: the incoming one (if any) first, then the outgoing ones."""
        return self.ties_in + self.ties_out


@dataclass(frozen=True)
class SharedKey:
    """One consensus entry: ``w`` of ``bus`` or ``P``/``Q`` on ``branch`` (into ``bus``), on one phase."""

    quantity: Quantity
    branch: str
    bus: str
    phase: str

    def to_json(self) -> dict[str, str]:
        return {"quantity": self.quantity, "branch": self.branch, "bus": self.bus, "phase": self.phase}


@dataclass(frozen=True)
class Partition:
    """A feeder split into connected areas joined by tie lines into a tree.

    ``method`` is ``"spectral"``, ``"spectral+balance"`` or ``"explicit"``; ``repairs`` says, one
    line per step, what the repair of the clustering moved (empty when nothing needed fixing).
    """

    areas: tuple[Area, ...]
    ties: tuple[Tie, ...]
    bus_area: Mapping[str, int] = field(compare=False)
    method: str
    repairs: tuple[str, ...] = ()

    @property
    def n_areas(self) -> int:
        return len(self.areas)

    def area(self, number: int) -> Area:
        """The area with this number (1-based); ValueError for an unknown number."""
        ok = isinstance(number, int | np.integer) and not isinstance(number, bool)
        if not (ok and 1 <= number <= len(self.areas)):
            raise PartitionError(f"no area {number!r}: this partition has areas 1..{len(self.areas)}")
        return self.areas[int(number) - 1]

    def sizes(self) -> tuple[int, ...]:
        """Bus count of each area, area 1 first."""
        return tuple(len(a.buses) for a in self.areas)

    def to_json(self) -> dict[str, Any]:
        """A JSON-ready description; the ``areas``/``area``/``buses``/``pvs``/``ties`` keys are a contract."""
        keys = shared_keys(self)
        areas = []
        for a in self.areas:
            idx = area_shared_index(self, a.area)
            areas.append(
                {
                    "area": a.area,
                    "buses": list(a.buses),
                    "pvs": list(a.pvs),
                    "ties": [t.to_json() for t in a.ties],
                    "root_bus": a.root_bus,
                    "shared": [{"index": int(i), **keys[i].to_json()} for i in idx],
                }
            )
        return {
            "areas": areas,
            "ties": [t.to_json() for t in self.ties],
            "sizes": list(self.sizes()),
            "method": self.method,
            "repairs": list(self.repairs),
        }


# shared variables ---------------------------------------------------------------------------


def shared_keys(partition: Partition) -> tuple[SharedKey, ...]:
    """Every consensus entry in the global order: tie by tie, then w, P, Q, then phase."""
    return tuple(SharedKey(q, t.branch, t.to_bus, ph) for t in partition.ties for q in QUANTITIES for ph in t.phases)


def area_shared_index(partition: Partition, area: int) -> np.ndarray:
    """Ascending indices into ``shared_keys(partition)`` of the entries ``area`` holds."""
    area = partition.area(area).area  # validates the number
    out: list[int] = []
    pos = 0
    for t in partition.ties:
        n = len(QUANTITIES) * len(t.phases)
        if area in (t.from_area, t.to_area):
            out.extend(range(pos, pos + n))
        pos += n
    return np.asarray(out, dtype=np.intp)


def area_shared_keys(partition: Partition, area: int) -> tuple[SharedKey, ...]:
    """The keys ``area`` holds, in global order (the same order as ``area_shared_index``)."""
    keys = shared_keys(partition)
    return tuple(keys[i] for i in area_shared_index(partition, area))


# construction --------------------------------------------------------------------------------


def check_assignment(tree: FeederTree, assignment: Mapping[str, int], n_areas: int) -> dict[str, int]:
    """Validate an explicit bus -> area map; any problem is a one-line ValueError naming bus or area."""
    known = set(tree.buses)
    for bus in assignment:
        if bus not in known:
            raise PartitionError(f"assignment: unknown bus {bus!r}")
    for bus in tree.buses:
        if bus not in assignment:
            raise PartitionError(f"assignment: bus {bus!r} has no area")
    for bus in tree.buses:
        value = assignment[bus]
        if isinstance(value, bool) or not isinstance(value, int | np.integer):
            raise PartitionError(f"assignment: bus {bus!r}: area must be an integer (value {value!r})")
    result = {bus: int(assignment[bus]) for bus in tree.buses}
    used = sorted(set(result.values()))
    if used != list(range(1, n_areas + 1)):
        wrong = [a for a in used if not 1 <= a <= n_areas]
        missing = [a for a in range(1, n_areas + 1) if a not in used]
        detail = f"area {wrong[0]} is outside 1..{n_areas}" if wrong else f"area {missing[0]} has no buses"
        raise PartitionError(f"assignment: area numbers must be exactly 1..{n_areas}: {detail}")
    if result[tree.source] != 1:
        raise PartitionError(
            f"assignment: the source bus {tree.source!r} must be in area 1 (value {result[tree.source]})")
    for number in range(1, n_areas + 1):
        members = [b for b in tree.order if result[b] == number]
        roots = tree.component_roots(members)
        top = roots[members[0]]
        stray = next((b for b in members if roots[b] != top), None)
        if stray is not None:
            raise PartitionError(
                f"assignment: area {number} is not connected: bus {stray!r} is cut off from its root {top!r}"
            )
    return result


def build_partition(
    feeder: Feeder,
    tree: FeederTree,
    bus_area: Mapping[str, int],
    *,
    method: str,
    repairs: tuple[str, ...] = (),
) -> Partition:
    """Assemble areas and ties from a complete bus -> area map of connected areas numbered 1..n.

    Checks the invariants (every bus once, areas connected, areas + ties form a tree) and raises
    AssertionError if one fails: a failure here is a bug in the caller, not bad user input.
    """
    n = max(bus_area.values())
    if set(bus_area) != set(tree.buses) or sorted(set(bus_area.values())) != list(range(1, n + 1)):
        raise AssertionError("partition: bus -> area map is not a complete numbering 1..n")
    members: dict[int, list[str]] = {a: [] for a in range(1, n + 1)}
    for bus in tree.order:
        members[bus_area[bus]].append(bus)
    roots: dict[int, str] = {}
    for a, buses in members.items():
        pieces = set(tree.component_roots(buses).values())
        if len(pieces) != 1:
            raise AssertionError(f"partition: area {a} is not connected ({len(pieces)} pieces)")
        roots[a] = buses[0]  # BFS order: the first bus is the topmost one
    if roots[bus_area[tree.source]] != tree.source or bus_area[tree.source] != 1:
        raise AssertionError("partition: area 1 must hold the source bus")

    ties: list[Tie] = []
    for bus in tree.order[1:]:
        up = tree.parent[bus]
        if bus_area[up] != bus_area[bus]:
            branch = tree.parent_branch[bus]
            ties.append(Tie(branch, up, bus, bus_area[up], bus_area[bus], tree.branch_phases[branch]))
    ties.sort(key=lambda t: t.to_area)
    # tree property: n areas, n - 1 ties, each non-source area entered once at its root
    if len(ties) != n - 1 or [t.to_area for t in ties] != list(range(2, n + 1)):
        raise AssertionError("partition: areas and ties do not form a tree")
    for t in ties:
        if t.to_bus != roots[t.to_area]:
            raise AssertionError(f"partition: tie {t.branch!r} does not enter area {t.to_area} at its root")

    pvs: dict[int, list[str]] = {a: [] for a in range(1, n + 1)}
    for pv in feeder.pvs:
        pvs[bus_area[pv.bus]].append(pv.name)
    areas = tuple(
        Area(
            area=a,
            buses=tuple(members[a]),
            root_bus=roots[a],
            pvs=tuple(pvs[a]),
            ties_in=tuple(t for t in ties if t.to_area == a),
            ties_out=tuple(t for t in ties if t.from_area == a),
        )
        for a in range(1, n + 1)
    )
    frozen_map = MappingProxyType({b: bus_area[b] for b in tree.buses})
    return Partition(areas=areas, ties=tuple(ties), bus_area=frozen_map, method=method, repairs=repairs)
