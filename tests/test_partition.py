"""Partitioning a feeder into areas: spectral clustering, repair, explicit assignment, shared keys."""

from __future__ import annotations

import itertools
import json
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import extods.partition.spectral as spectral
from extods.feeder.model import Feeder, load_feeder
from extods.partition import (
    FeederTree,
    Partition,
    SharedKey,
    area_shared_index,
    area_shared_keys,
    partition_feeder,
    shared_keys,
)

ZERO3 = [[0.0] * 3 for _ in range(3)]
REPO = Path(__file__).resolve().parents[1]


def make_feeder(
    edges: Sequence[tuple[str, str]],
    *,
    source: str | None = None,
    phases: Mapping[tuple[str, str], Sequence[str]] | None = None,
    pvs: Sequence[tuple[str, str]] = (),
    open_edges: Sequence[tuple[str, str]] = (),
) -> Feeder:
    """A feeder from an edge list; branch ``f-t`` is named ``f-t``, all buses three-phase.

    ``phases`` overrides a branch's phases, ``pvs`` is (name, bus) pairs, ``open_edges`` are added
    as open switches.
    """
    phases = phases or {}
    names: list[str] = []
    for e in [*edges, *open_edges]:
        for b in e:
            if b not in names:
                names.append(b)
    branches = [
        {
            "name": f"{f}-{t}",
            "from_bus": f,
            "to_bus": t,
            "phases": list(phases.get((f, t), "abc")),
            "r_ohm": ZERO3,
            "x_ohm": ZERO3,
        }
        for f, t in edges
    ] + [
        {
            "name": f"{f}-{t}",
            "from_bus": f,
            "to_bus": t,
            "phases": ["a", "b", "c"],
            "kind": "switch",
            "closed": False,
            "r_ohm": ZERO3,
            "x_ohm": ZERO3,
        }
        for f, t in open_edges
    ]
    return Feeder.model_validate(
        {
            "name": "test",
            "source": {"bus": source or names[0]},
            "buses": [{"name": b, "phases": ["a", "b", "c"], "base_kv": 4.16} for b in names],
            "branches": branches,
            "pvs": [
                {"name": n, "bus": b, "phases": ["a", "b", "c"], "kva_rating": 10.0, "kw_available": 8.0}
                for n, b in pvs
            ],
        }
    )


def chain(prefix: str, start: str, n: int) -> list[tuple[str, str]]:
    """Edges start-prefix1-prefix2-...-prefix{n}."""
    buses = [start] + [f"{prefix}{i}" for i in range(1, n + 1)]
    return list(itertools.pairwise(buses))


def area_sets(p: Partition) -> list[set[str]]:
    return [set(a.buses) for a in p.areas]


def check_invariants(feeder: Feeder, p: Partition, n_areas: int) -> None:
    """Everything a valid partition promises, checked from the feeder itself."""
    tree = FeederTree.from_feeder(feeder)
    all_buses = [b for a in p.areas for b in a.buses]
    assert sorted(all_buses) == sorted(tree.buses)  # every bus exactly once
    assert len(p.areas) == n_areas
    assert [a.area for a in p.areas] == list(range(1, n_areas + 1))
    assert p.areas[0].root_bus == feeder.source.bus
    assert dict(p.bus_area) == {b: a.area for a in p.areas for b in a.buses}
    for a in p.areas:
        # connected: every bus but the root has its parent in the area
        assert all(tree.parent[b] in a.buses for b in a.buses if b != a.root_bus)
        assert a.root_bus == a.buses[0]
        assert list(a.buses) == sorted(a.buses, key=tree.rank.__getitem__)
        assert len(a.ties_in) == (0 if a.area == 1 else 1)
    # tree: n-1 ties, each entering a distinct non-source area at its root from its parent side
    assert len(p.ties) == n_areas - 1
    closed = {br.name: br for br in feeder.branches if br.closed}
    for t in p.ties:
        assert p.bus_area[t.from_bus] == t.from_area != t.to_area == p.bus_area[t.to_bus]
        assert t.to_bus == p.areas[t.to_area - 1].root_bus
        assert tree.parent[t.to_bus] == t.from_bus
        assert {closed[t.branch].from_bus, closed[t.branch].to_bus} == {t.from_bus, t.to_bus}
        assert t.phases == tuple(closed[t.branch].phases)
    assert [t.to_area for t in p.ties] == list(range(2, n_areas + 1))
    crossing = [br.name for br in closed.values() if p.bus_area[br.from_bus] != p.bus_area[br.to_bus]]
    assert sorted(crossing) == sorted(t.branch for t in p.ties)
    # numbering: non-source areas by ascending size
    sizes = [len(a.buses) for a in p.areas[1:]]
    if p.method == "spectral":
        assert sizes == sorted(sizes)


# hand-made feeders with an obvious answer ---------------------------------------------------


def test_path_splits_in_the_middle() -> None:
    feeder = make_feeder(chain("n", "s", 7))  # 8 buses in a row
    p = partition_feeder(feeder, 2)
    check_invariants(feeder, p, 2)
    assert area_sets(p) == [{"s", "n1", "n2", "n3"}, {"n4", "n5", "n6", "n7"}]
    (tie,) = p.ties
    assert (tie.branch, tie.from_bus, tie.to_bus, tie.from_area, tie.to_area) == ("n3-n4", "n3", "n4", 1, 2)
    assert p.repairs == ()
    assert p.method == "spectral"


def test_y_puts_each_arm_in_its_own_area() -> None:
    edges = chain("a", "s", 5) + chain("b", "a5", 6) + chain("c", "a5", 6)
    feeder = make_feeder(edges)
    p = partition_feeder(feeder, 3)
    check_invariants(feeder, p, 3)
    arm_b = {f"b{i}" for i in range(1, 7)}
    arm_c = {f"c{i}" for i in range(1, 7)}
    stem = {"s", "a1", "a2", "a3", "a4"}
    sets = area_sets(p)
    assert stem <= sets[0]
    assert any(arm_b <= s for s in sets[1:]) and any(arm_c <= s for s in sets[1:])
    # the two arms have equal size, so they are numbered by BFS order of their roots (b before c)
    if len(sets[1]) == len(sets[2]):
        assert sets[1] & arm_b and sets[2] & arm_c


def test_tree_with_a_lateral_splits_main_line_and_lateral() -> None:
    # main line s m1..m15, lateral l1..l8 off m8: upstream main, downstream main, lateral
    feeder = make_feeder(chain("m", "s", 15) + chain("l", "m8", 8))
    p = partition_feeder(feeder, 3)
    check_invariants(feeder, p, 3)
    upstream = {"s"} | {f"m{i}" for i in range(1, 8)}
    downstream = {f"m{i}" for i in range(8, 16)}
    lateral = {f"l{i}" for i in range(1, 9)}
    assert area_sets(p) == [upstream, downstream, lateral]  # equal sizes: m8 comes before l1 in BFS
    assert [(t.branch, t.from_area, t.to_area) for t in p.ties] == [("m7-m8", 1, 2), ("m8-l1", 2, 3)]
    assert p.areas[1].ties_in == (p.ties[0],) and p.areas[1].ties_out == (p.ties[1],)


def test_tie_is_oriented_away_from_source_even_if_branch_is_not() -> None:
    # the branch between the halves is written to -> from in the file
    edges = [*chain("n", "s", 3), ("n4", "n3"), ("n4", "n5"), ("n5", "n6"), ("n6", "n7")]
    feeder = make_feeder(edges, phases={("n4", "n3"): "ac"})
    p = partition_feeder(feeder, 2)
    (tie,) = p.ties
    assert (tie.branch, tie.from_bus, tie.to_bus, tie.phases) == ("n4-n3", "n3", "n4", ("a", "c"))
    check_invariants(feeder, p, 2)


def test_pvs_go_to_the_area_of_their_bus() -> None:
    feeder = make_feeder(chain("n", "s", 7), pvs=[("pv_far", "n7"), ("pv_near", "n1"), ("pv_mid", "n5")])
    p = partition_feeder(feeder, 2)
    assert p.areas[0].pvs == ("pv_near",)
    assert p.areas[1].pvs == ("pv_far", "pv_mid")  # feeder-file order


def test_open_switch_does_not_connect() -> None:
    # the open switch would close a loop s..n7 -> s; open, the feeder is still a path
    feeder = make_feeder(chain("n", "s", 7), open_edges=[("n7", "s")])
    p = partition_feeder(feeder, 2)
    check_invariants(feeder, p, 2)
    assert all(t.branch != "n7-s" for t in p.ties)


def test_one_area_and_one_area_per_bus() -> None:
    feeder = make_feeder(chain("a", "s", 3) + chain("b", "a1", 2))
    one = partition_feeder(feeder, 1)
    check_invariants(feeder, one, 1)
    assert one.ties == () and one.areas[0].buses[0] == "s"
    n = len(feeder.buses)
    each = partition_feeder(feeder, n)
    check_invariants(feeder, each, n)
    assert all(len(a.buses) == 1 for a in each.areas)


def test_same_seed_same_partition() -> None:
    feeder = make_feeder(chain("a", "s", 8) + chain("b", "a3", 7) + chain("c", "a6", 5))
    assert partition_feeder(feeder, 3, seed=4) == partition_feeder(feeder, 3, seed=4)


@pytest.mark.parametrize("embedding", ["njw", "sklearn"])
@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_random_trees_give_valid_partitions(embedding: str, data: st.DataObject) -> None:
    n = data.draw(st.integers(min_value=2, max_value=30), label="buses")
    parents = [data.draw(st.integers(min_value=0, max_value=i - 1)) for i in range(1, n)]
    edges = [(f"b{p}", f"b{i}") for i, p in enumerate(parents, start=1)]
    source = data.draw(st.sampled_from([f"b{i}" for i in range(n)]), label="source")
    n_areas = data.draw(st.integers(min_value=1, max_value=min(n, 6)), label="n_areas")
    seed = data.draw(st.integers(min_value=0, max_value=3), label="seed")
    feeder = make_feeder(edges, source=source)
    p = partition_feeder(feeder, n_areas, seed=seed, embedding=embedding)  # type: ignore[arg-type]
    check_invariants(feeder, p, n_areas)


# bad input ----------------------------------------------------------------------------------


@pytest.mark.parametrize("n_areas", [0, -1, 5, True, 2.0])
def test_bad_area_count(n_areas: object) -> None:
    feeder = make_feeder(chain("n", "s", 3))
    with pytest.raises(ValueError, match=r"n_areas must be an integer from 1 to 4") as exc:
        partition_feeder(feeder, n_areas)  # type: ignore[arg-type]
    assert "\n" not in str(exc.value)


def test_loop_and_island_are_rejected() -> None:
    loop = r"feeder test: not radial: closed branch '[ns0-9-]+' \([ns0-9-]+\) closes a loop"
    with pytest.raises(ValueError, match=loop):
        partition_feeder(make_feeder([*chain("n", "s", 3), ("n3", "s")]), 2)
    island = make_feeder(chain("n", "s", 3), open_edges=[("n3", "x")])
    with pytest.raises(ValueError, match=r"1 bus\(es\) not connected to source 's'.*'x'"):
        partition_feeder(island, 2)


# explicit assignment ------------------------------------------------------------------------

PATH6 = chain("n", "s", 5)  # s n1 n2 n3 n4 n5


def test_explicit_assignment_is_used_as_given() -> None:
    feeder = make_feeder(PATH6 + chain("l", "n2", 2), phases={("n2", "l1"): "b"})
    assignment = {"s": 1, "n1": 1, "n2": 1, "n3": 3, "n4": 3, "n5": 3, "l1": 2, "l2": 2}
    p = partition_feeder(feeder, 3, assignment=assignment)
    check_invariants(feeder, p, 3)
    assert p.method == "explicit" and p.repairs == ()
    assert [a.buses for a in p.areas] == [("s", "n1", "n2"), ("l1", "l2"), ("n3", "n4", "n5")]
    assert [(t.branch, t.to_area) for t in p.ties] == [("n2-l1", 2), ("n2-n3", 3)]
    assert p.areas[0].ties_out == p.ties and p.areas[0].ties_in == ()


@pytest.mark.parametrize(
    ("assignment", "message"),
    [
        ({"s": 1, "n1": 1, "n2": 1, "n3": 2, "n4": 2, "n5": 2, "zz": 2}, r"unknown bus 'zz'"),
        ({"s": 1, "n1": 1, "n2": 1, "n3": 2, "n4": 2}, r"bus 'n5' has no area"),
        (
            {"s": 1, "n1": 1, "n2": 2, "n3": 1, "n4": 2, "n5": 2},
            r"area 1 is not connected: bus 'n3' is cut off from its root 's'",
        ),
        ({"s": 1, "n1": 1, "n2": 1, "n3": 3, "n4": 3, "n5": 3}, r"exactly 1\.\.2: area 3 is outside"),
        ({"s": 1, "n1": 1, "n2": 1, "n3": 1, "n4": 1, "n5": 1}, r"exactly 1\.\.2: area 2 has no buses"),
        ({"s": 0, "n1": 1, "n2": 1, "n3": 2, "n4": 2, "n5": 2}, r"area 0 is outside 1\.\.2"),
        ({"s": 2, "n1": 2, "n2": 2, "n3": 1, "n4": 1, "n5": 1}, r"source bus 's' must be in area 1"),
        ({"s": 1, "n1": 1, "n2": 1, "n3": "2", "n4": 2, "n5": 2}, r"bus 'n3': area must be an integer"),
    ],
)
def test_explicit_assignment_errors(assignment: dict[str, int], message: str) -> None:
    with pytest.raises(ValueError, match=message) as exc:
        partition_feeder(make_feeder(PATH6), 2, assignment=assignment)
    assert "\n" not in str(exc.value) and str(exc.value).startswith("assignment: ")


# repair -------------------------------------------------------------------------------------


def test_repair_splits_and_merges_a_disconnected_cluster(monkeypatch: pytest.MonkeyPatch) -> None:
    # path s n1 .. n9; k-means (forced) puts n4 into the far cluster: it becomes an island
    feeder = make_feeder(chain("n", "s", 9))
    forced = {"s": 0, "n1": 0, "n2": 0, "n3": 0, "n4": 1, "n5": 0, "n6": 0, "n7": 1, "n8": 1, "n9": 1}

    def fake(tree_: FeederTree, n_areas: int, **_: object) -> np.ndarray:
        return np.array([forced[b] for b in tree_.buses])

    monkeypatch.setattr(spectral, "spectral_labels", fake)
    p = partition_feeder(feeder, 2)
    check_invariants(feeder, p, 2)
    # pieces: {s..n3} (4), {n4} (1), {n5, n6} (2), {n7..n9} (3): n4 merges up into s..n3 (tie:
    # one branch each side, lower number wins), then {n5, n6} (now the smallest) into the same
    assert area_sets(p) == [{"s", "n1", "n2", "n3", "n4", "n5", "n6"}, {"n7", "n8", "n9"}]
    assert len(p.repairs) == 4
    assert p.repairs[0].startswith("cluster 0 was not connected: split into 2 pieces")
    assert p.repairs[1].startswith("cluster 1 was not connected: split into 2 pieces")
    assert p.repairs[2] == "merged bus 'n4' (piece rooted at 'n4') into the piece rooted at 's'"
    assert p.repairs[3] == "merged buses 'n5', 'n6' (piece rooted at 'n5') into the piece rooted at 's'"
    assert p.to_json()["repairs"] == list(p.repairs)


def test_repair_numbering_by_size_then_bfs_order() -> None:
    # star: s with three arms of sizes 3, 2, 2 (in file order x, y, z)
    feeder = make_feeder(chain("x", "s", 3) + chain("y", "s", 2) + chain("z", "s", 2))
    tree = FeederTree.from_feeder(feeder)
    labels = {b: {"s": 0, "x": 1, "y": 2, "z": 3}[b[0]] for b in tree.buses}
    bus_area, repairs = spectral.repair_labels(tree, labels, 4)
    assert repairs == []
    assert [bus_area[b] for b in ("s", "y1", "z1", "x1")] == [1, 2, 3, 4]


# shared variables ---------------------------------------------------------------------------


def test_shared_key_order_and_area_indices() -> None:
    # s - n1 | n2 - n3 (tie n1-n2 on a, c) and lateral n1 | l1 (tie n1-l1 on b)
    feeder = make_feeder(
        [("s", "n1"), ("n1", "n2"), ("n2", "n3"), ("n1", "l1")], phases={("n1", "n2"): "ac", ("n1", "l1"): "b"}
    )
    p = partition_feeder(feeder, 3, assignment={"s": 1, "n1": 1, "n2": 3, "n3": 3, "l1": 2})
    assert [t.branch for t in p.ties] == ["n1-l1", "n1-n2"]  # by to_area
    keys = shared_keys(p)
    expected = [SharedKey(q, "n1-l1", "l1", "b") for q in ("w", "P", "Q")] + [
        SharedKey(q, "n1-n2", "n2", ph) for q in ("w", "P", "Q") for ph in ("a", "c")
    ]
    assert list(keys) == expected
    assert area_shared_index(p, 1).tolist() == list(range(9))
    assert area_shared_index(p, 2).tolist() == [0, 1, 2]
    assert area_shared_index(p, 3).tolist() == [3, 4, 5, 6, 7, 8]
    assert area_shared_index(p, 2).dtype == np.intp
    assert area_shared_keys(p, 3) == tuple(expected[3:])
    assert area_shared_index(p, np.int64(2)).tolist() == [0, 1, 2]
    for bad in (4, 0, True):
        with pytest.raises(ValueError, match=r"no area .*: this partition has areas 1\.\.3"):
            area_shared_index(p, bad)
    # every key is held by exactly the two end areas of its tie
    counts = np.zeros(len(keys), dtype=int)
    for a in p.areas:
        counts[area_shared_index(p, a.area)] += 1
    assert counts.tolist() == [2] * len(keys)


def test_single_area_shares_nothing() -> None:
    p = partition_feeder(make_feeder(PATH6), 1)
    assert shared_keys(p) == () and area_shared_index(p, 1).size == 0


def test_to_json_contract() -> None:
    feeder = make_feeder(PATH6 + chain("l", "n2", 2), pvs=[("pv1", "l2")])
    p = partition_feeder(feeder, 3, assignment={"s": 1, "n1": 1, "n2": 1, "n3": 3, "n4": 3, "n5": 3, "l1": 2, "l2": 2})
    data = json.loads(json.dumps(p.to_json()))
    assert set(data) == {"areas", "ties", "sizes", "method", "repairs"}
    assert data["sizes"] == [3, 2, 3]
    assert data["method"] == "explicit"
    a2 = data["areas"][1]
    assert {"area", "buses", "pvs", "ties", "root_bus", "shared"} <= set(a2)
    assert (a2["area"], a2["buses"], a2["pvs"], a2["root_bus"]) == (2, ["l1", "l2"], ["pv1"], "l1")
    assert a2["ties"] == [
        {"branch": "n2-l1", "from_bus": "n2", "to_bus": "l1", "from_area": 1, "to_area": 2, "phases": ["a", "b", "c"]}
    ]
    assert [s["index"] for s in a2["shared"]] == list(range(9))
    assert a2["shared"][0] == {"index": 0, "quantity": "w", "branch": "n2-l1", "bus": "l1", "phase": "a"}
    assert len(data["areas"][0]["ties"]) == 2 and len(data["ties"]) == 2


# IEEE 123 -----------------------------------------------------------------------------------

IEEE123 = REPO / "feeders" / "ieee123.json"


@pytest.mark.skipif(not IEEE123.exists(), reason="feeders/ieee123.json not generated yet")
def test_ieee123_in_five_areas() -> None:
    feeder = load_feeder(IEEE123)
    p = partition_feeder(feeder, 5, seed=0)
    check_invariants(feeder, p, 5)
    assert sum(p.sizes()) == len(feeder.buses) == 130
    assert p == partition_feeder(feeder, 5, seed=0)
    assert sum(len(a.pvs) for a in p.areas) == len(feeder.pvs)
