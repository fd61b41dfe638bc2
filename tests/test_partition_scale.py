"""Partition at scale: a synthetic radial feeder of a few thousand buses in 20 areas, and balancing."""

from __future__ import annotations

import json
import subprocess
import sys

import networkx as nx
import pytest

from extods.feeder.model import save_feeder
from extods.feeder.synthetic import random_parents, random_radial_feeder
from extods.partition import FeederTree, partition_feeder
from extods.partition.balance import balance_areas
from extods.partition.spectral import DENSE_EIGEN_LIMIT
from test_partition import check_invariants

N_BUSES = 3000


@pytest.fixture(scope="module")
def big_feeder():
    feeder = random_radial_feeder(N_BUSES, seed=7)
    assert len(feeder.buses) > DENSE_EIGEN_LIMIT  # the sparse eigensolver path
    return feeder


def area_graph(p) -> nx.Graph:
    g = nx.Graph()
    g.add_nodes_from(a.area for a in p.areas)
    g.add_edges_from((t.from_area, t.to_area) for t in p.ties)
    return g


def test_synthetic_feeder_is_a_random_tree() -> None:
    parent = random_parents(500, seed=3)
    assert all(0 <= parent[i] < i for i in range(1, 500))
    g = nx.Graph((int(parent[i]), i) for i in range(1, 500))
    assert nx.is_tree(g)
    assert list(random_parents(500, seed=3)) == list(parent)
    assert list(random_parents(500, seed=4)) != list(parent)


def test_twenty_areas_of_a_large_feeder_are_connected_and_a_tree(big_feeder) -> None:
    p = partition_feeder(big_feeder, 20, seed=0)
    check_invariants(big_feeder, p, 20)
    tree = FeederTree.from_feeder(big_feeder)
    # independent check with networkx: each area induces a connected subgraph, areas + ties a tree
    g = nx.Graph((br.from_bus, br.to_bus) for br in big_feeder.branches if br.closed)
    for a in p.areas:
        assert nx.is_connected(g.subgraph(a.buses)), f"area {a.area}"
    assert nx.is_tree(area_graph(p))
    assert sum(p.sizes()) == len(tree.buses) == N_BUSES
    assert p.to_json()["sizes"] == list(p.sizes())


def test_balance_reduces_the_size_spread(big_feeder) -> None:
    plain = partition_feeder(big_feeder, 20, seed=0)
    balanced = partition_feeder(big_feeder, 20, seed=0, balance=1.5)
    check_invariants(big_feeder, balanced, 20)
    assert nx.is_tree(area_graph(balanced))
    spread = max(plain.sizes()) / min(plain.sizes())
    spread_b = max(balanced.sizes()) / min(balanced.sizes())
    assert spread > 1.5  # the synthetic feeder has something to balance
    assert spread_b < spread
    assert balanced.method == "spectral+balance"
    assert balanced.repairs[-1].startswith("balance: ")
    # a target already met moves nothing
    tree = FeederTree.from_feeder(big_feeder)
    result = balance_areas(tree, dict(plain.bus_area), spread + 1.0)
    assert result.moves == 0 and result.bus_area == dict(plain.bus_area)


def test_balance_on_a_path_follows_the_rule() -> None:
    from test_partition import chain, make_feeder

    feeder = make_feeder(chain("n", "s", 11))  # 12 buses in a row
    tree = FeederTree.from_feeder(feeder)
    skewed = {b: (1 if tree.rank[b] < 2 else 2 if tree.rank[b] < 10 else 3) for b in tree.buses}  # 2, 8, 2
    result = balance_areas(tree, skewed, 1.0)
    # step 1: pair (1, 2) differs by 6: area 2 hands its top 3 buses to area 1 -> 5, 5, 2;
    # step 2: pair (2, 3) differs by 3: ideal 1.5, the smaller cut (1 bus) -> 5, 4, 3; then every
    # adjacent pair differs by 1 and no step is allowed (pairwise steps only: 4, 4, 4 is not reached)
    sizes = [list(result.bus_area.values()).count(a) for a in (1, 2, 3)]
    assert sizes == [5, 4, 3] and result.moves == 2 and result.buses_moved == 4
    assert [result.bus_area[f"n{i}"] for i in (4, 5, 8, 9)] == [1, 2, 2, 3]
    with pytest.raises(ValueError, match="balance must be a max/min size ratio >= 1"):
        balance_areas(tree, skewed, 0.9)
    with pytest.raises(ValueError, match="balance applies to the spectral partition"):
        partition_feeder(feeder, 3, assignment=skewed, balance=2.0)


def test_cli_reports_sizes(tmp_path) -> None:
    path = tmp_path / "syn.json"
    save_feeder(random_radial_feeder(400, seed=2), path)
    cmd = [sys.executable, "-m", "extods.cli.main", "partition", "--feeder", str(path), "--areas", "6"]
    text = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout
    assert "sizes: min" in text
    data = json.loads(subprocess.run([*cmd, "--json", "--balanced"], capture_output=True, text=True,
                                     check=True).stdout)
    assert len(data["sizes"]) == 6 and sum(data["sizes"]) == 400
    assert data["method"] == "spectral+balance"
