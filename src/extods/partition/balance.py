"""Size balancing on top of a partition: move boundary subtrees between neighbouring areas.

Spectral clustering follows the feeder's shape, not its bus count, so on a large feeder the largest
area can hold many times the buses of the smallest, and the largest area's re-solve is every
iteration's bottleneck. ``balance_areas`` evens the sizes out with one kind of step, which keeps
every area connected and the areas with their ties a tree:

A step moves buses between two areas X (larger) and Y (smaller) joined by a tie, cutting X at one
bus v (not X's root) into the part of X below v and the rest (which holds X's root):

- Y is a child of X (its tie leaves X at bus u):
  - v on the path from u up to X's root: the part below v joins Y (Y's root becomes v), or
  - v off that path: the rest of X joins Y (Y now holds X's old root and becomes the parent of X,
    whose root becomes v);
- Y is X's parent: the rest of X joins Y, X keeps the part below v (X's root becomes v).

Among the possible cuts the step takes the one whose moved size s is nearest (|X| - |Y|) / 2,
smaller s first on equal distance, then the earlier v in BFS order; it is allowed only when
0 < s < |X| - |Y|, so the sum of squared sizes strictly falls and the procedure ends.

Rule: while max/min size > ``factor``, take the adjacent pair with the largest size difference
(equal differences: the tie entering the lower-numbered child area first) that has an allowed
step and make that step; stop when the target is met, no pair has an allowed step, or after
``max_moves`` steps. Child areas hanging off a moved piece simply hang off its new area; other
areas are untouched. The caller renumbers the areas (see ``extods.partition.spectral``).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

from extods.partition.graph import FeederTree, PartitionError


@dataclass(frozen=True)
class BalanceResult:
    """The bus -> area map after balancing (same area labels as given) and what happened."""

    bus_area: dict[str, int]
    moves: int
    buses_moved: int
    ratio_before: float
    ratio_after: float

    def describe(self, factor: float) -> str:
        """One line for ``Partition.repairs``."""
        met = "met" if self.ratio_after <= factor else "not met (no allowed step left)"
        return (
            f"balance: {self.moves} moves of {self.buses_moved} buses between neighbouring areas,"
            f" max/min size {self.ratio_before:.2f} -> {self.ratio_after:.2f} (target {factor:g}: {met})"
        )


def _ratio(sizes: Mapping[int, int]) -> float:
    return max(sizes.values()) / min(sizes.values())


class _State:
    """Mutable areas during balancing: members, roots, and subtree sizes cached per area."""

    def __init__(self, tree: FeederTree, bus_area: Mapping[str, int]) -> None:
        self.tree = tree
        self.area_of = {b: int(bus_area[b]) for b in tree.buses}
        self.children: dict[str, list[str]] = {b: [] for b in tree.buses}
        for b in tree.order[1:]:
            self.children[tree.parent[b]].append(b)
        self.members: dict[int, set[str]] = {}
        for b in tree.order:
            self.members.setdefault(self.area_of[b], set()).add(b)
        self.root = {a: min(m, key=tree.rank.__getitem__) for a, m in self.members.items()}
        self._sub: dict[int, dict[str, int]] = {}

    def size(self, area: int) -> int:
        return len(self.members[area])

    def parent_tie(self, area: int) -> tuple[int, str] | None:
        """(parent area, bus u in it the tie leaves from), or None for the source's area."""
        up = self.tree.parent.get(self.root[area])
        return None if up is None else (self.area_of[up], up)

    def subtree_sizes(self, area: int) -> dict[str, int]:
        """Size of the part of ``area`` below each of its buses (the bus included)."""
        cached = self._sub.get(area)
        if cached is not None:
            return cached
        sizes: dict[str, int] = {}
        for b in sorted(self.members[area], key=self.tree.rank.__getitem__, reverse=True):
            sizes[b] = 1 + sum(sizes[c] for c in self.children[b] if self.area_of[c] == area)
        self._sub[area] = sizes
        return sizes

    def piece(self, area: int, v: str) -> list[str]:
        """The buses of ``area`` at and below ``v``."""
        out, stack = [], [v]
        while stack:
            b = stack.pop()
            out.append(b)
            stack.extend(c for c in self.children[b] if self.area_of[c] == area)
        return out

    def best_cut(self, big: int, small: int, small_is_child: bool, u: str) -> tuple[str, str, int] | None:
        """(cut bus v, "below" or "rest", moved size s) of the allowed step from ``big`` to ``small``, if any."""
        limit = self.size(big) - self.size(small)
        ideal = limit / 2.0
        sub = self.subtree_sizes(big)
        rank = self.tree.rank
        root = self.root[big]
        candidates: list[tuple[str, str, int]] = []
        if small_is_child:
            path, v = set(), u
            while True:
                path.add(v)
                if v == root:
                    break
                candidates.append((v, "below", sub[v]))
                v = self.tree.parent[v]
            candidates += [(v, "rest", self.size(big) - s) for v, s in sub.items() if v not in path]
        else:
            candidates = [(v, "rest", self.size(big) - s) for v, s in sub.items() if v != root]
        allowed = [(abs(s - ideal), s, rank[v], kind, v) for v, kind, s in candidates if 0 < s < limit]
        if not allowed:
            return None
        _, s, _, kind, v = min(allowed)
        return v, kind, s

    def move(self, big: int, small: int, v: str, kind: str) -> int:
        """Make the step; returns the number of buses moved."""
        below = self.piece(big, v)
        if kind == "below":  # the part of big below v joins its child area small
            moved = below
            self.root[small] = v
        else:  # the rest of big (its root included) joins small; big keeps the part below v
            keep = set(below)
            moved = [b for b in self.members[big] if b not in keep]
            if self.root[small] != self.root[big] and self.tree.parent.get(self.root[small]) in moved:
                self.root[small] = self.root[big]  # small was a child of big: it now holds big's old root
            self.root[big] = v
        for b in moved:
            self.area_of[b] = small
        self.members[big].difference_update(moved)
        self.members[small].update(moved)
        self._sub.pop(big, None)
        self._sub.pop(small, None)
        return len(moved)


def balance_areas(
    tree: FeederTree, bus_area: Mapping[str, int], factor: float, *, max_moves: int | None = None
) -> BalanceResult:
    """Even out area sizes by the rule in the module docstring; ``factor`` >= 1 is the max/min target."""
    if not factor >= 1.0:
        raise PartitionError(f"balance must be a max/min size ratio >= 1 (value {factor!r})")
    state = _State(tree, bus_area)
    areas = sorted(state.members)
    limit = max_moves if max_moves is not None else 100 * len(areas)
    sizes = {a: state.size(a) for a in areas}
    before = _ratio(sizes)
    moves = moved = 0
    while moves < limit and _ratio(sizes) > factor:
        pairs = []
        for child in areas:
            tie = state.parent_tie(child)
            if tie is None:
                continue
            parent, u = tie
            diff = abs(sizes[parent] - sizes[child])
            if diff > 1:
                pairs.append((-diff, child, parent, u))
        step = None
        for _, child, parent, u in sorted(pairs):
            big, small = (parent, child) if sizes[parent] > sizes[child] else (child, parent)
            cut = state.best_cut(big, small, small == child, u)
            if cut is not None:
                step = (big, small, cut[0], cut[1])
                break
        if step is None:
            break
        moved += state.move(*step)
        moves += 1
        sizes[step[0]], sizes[step[1]] = state.size(step[0]), state.size(step[1])
    return BalanceResult(dict(state.area_of), moves, moved, before, _ratio(sizes))
