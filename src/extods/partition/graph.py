"""The feeder as a rooted tree of buses: what partitioning needs to know about the topology.

Only closed branches connect buses. The tree is rooted at the source bus and explored breadth first;
a bus's neighbours are visited in the order their branches appear in the feeder file, so the BFS
order (and everything numbered by it) is a pure function of the file.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass

from extods.errors import InputError
from extods.feeder.model import Feeder


class PartitionError(InputError):
    """A feeder, an area count or an assignment the partition cannot use; the message is one line."""


@dataclass(frozen=True)
class FeederTree:
    """The closed-branch graph of a radial feeder, rooted at its source bus.

    ``parent[b]`` / ``parent_branch[b]`` name the bus one step nearer the source and the branch
    between them (absent for the source). ``order`` lists every bus in BFS order from the source;
    ``rank[b]`` is its position there.
    """

    source: str
    buses: tuple[str, ...]
    order: tuple[str, ...]
    rank: dict[str, int]
    parent: dict[str, str]
    parent_branch: dict[str, str]
    branch_phases: dict[str, tuple[str, ...]]
    neighbours: dict[str, tuple[tuple[str, str], ...]]

    @classmethod
    def from_feeder(cls, feeder: Feeder) -> FeederTree:
        """Build the tree; a loop of closed branches or a bus cut off from the source is a ValueError."""
        buses = tuple(b.name for b in feeder.buses)
        adj: dict[str, list[tuple[str, str]]] = {b: [] for b in buses}
        phases: dict[str, tuple[str, ...]] = {}
        for br in feeder.branches:
            if not br.closed:
                continue
            if br.from_bus == br.to_bus:
                raise PartitionError(f"feeder {feeder.name}: branch {br.name!r} connects bus {br.from_bus!r} to itself")
            adj[br.from_bus].append((br.to_bus, br.name))
            adj[br.to_bus].append((br.from_bus, br.name))
            phases[br.name] = tuple(br.phases)
        source = feeder.source.bus
        parent: dict[str, str] = {}
        parent_branch: dict[str, str] = {}
        rank = {source: 0}
        order = [source]
        queue = deque([source])
        while queue:
            bus = queue.popleft()
            for nb, name in adj[bus]:
                if name == parent_branch.get(bus):
                    continue
                if nb in rank:
                    raise PartitionError(
                        f"feeder {feeder.name}: not radial: closed branch {name!r} ({bus}-{nb}) closes a loop"
                    )
                rank[nb] = len(order)
                order.append(nb)
                parent[nb] = bus
                parent_branch[nb] = name
                queue.append(nb)
        if len(order) != len(buses):
            cut = [b for b in buses if b not in rank]
            shown = ", ".join(repr(b) for b in cut[:5]) + (" ..." if len(cut) > 5 else "")
            raise PartitionError(
                f"feeder {feeder.name}: {len(cut)} bus(es) not connected to source {source!r} "
                f"by closed branches: {shown}"
            )
        return cls(
            source=source,
            buses=buses,
            order=tuple(order),
            rank=rank,
            parent=parent,
            parent_branch=parent_branch,
            branch_phases=phases,
            neighbours={b: tuple(v) for b, v in adj.items()},
        )

    def component_roots(self, members: Iterable[str]) -> dict[str, str]:
        """For a set of buses, map each to the root (topmost bus) of its connected piece.

        In a rooted tree a bus starts a new piece exactly when its parent is outside the set, so one
        pass in BFS order labels every piece by its root.
        """
        inside = set(members)
        root: dict[str, str] = {}
        for bus in sorted(inside, key=self.rank.__getitem__):
            up = self.parent.get(bus)
            root[bus] = root[up] if up is not None and up in inside else bus
        return root
