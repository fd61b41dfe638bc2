"""Spectral clustering of the feeder graph into areas, with a deterministic repair step.

Clustering (Ng-Jordan-Weiss, as the reference paper describes it):

1. affinity W: 100 between buses joined by a closed branch, 0 otherwise (the scale does not matter
   for the normalised Laplacian; it is kept to match the paper);
2. L_sym = I - D^-1/2 W D^-1/2;
3. U = the g eigenvectors of L_sym with the smallest eigenvalues (g = number of areas), each
   column's sign fixed so its largest-magnitude entry is positive;
4. rows of U normalised to unit length;
5. k-means (scikit-learn ``KMeans``, k-means++ start, ``n_init=10``, ``random_state=seed``) on the rows.

This is not quite ``sklearn.cluster.SpectralClustering(affinity="precomputed")``: that one rescales
the eigenvectors by D^-1/2 instead of normalising rows. ``embedding="sklearn"`` selects it instead.

k-means does not know the graph, so a cluster can come out in several pieces. Repair rule:

1. split every cluster into its connected pieces (a piece starts at each member bus whose parent
   towards the source is not a member);
2. while there are more than ``n_areas`` pieces, take the smallest piece (equal sizes: the one whose
   root comes later in BFS order from the source) and merge it into the adjacent piece it shares the
   most closed branches with (equal counts: the one whose root comes first in BFS order, i.e. the
   lower provisional area number); each merge is one line in ``Partition.repairs``.

Merging two adjacent connected pieces keeps them connected, so the result is ``n_areas`` connected
areas; on a radial feeder they and their tie lines form a tree (checked when the partition is built).

Numbering: area 1 holds the source bus; the others are numbered by ascending size (largest = area
n), equal sizes by the BFS order of their root buses.

Large feeders (more than DENSE_EIGEN_LIMIT buses) take the sparse path: ARPACK (``eigsh``,
shift-invert just below 0) on the sparse L_sym. The eigensolver and k-means run with BLAS limited to
one thread (on a loaded machine BLAS threads fighting over the cores made IEEE 123 in 5 areas take
0.4-1.6 s instead of 0.04 s, and k-means at 5000 buses 3-10x slower; the result is the same).
``balance`` (a max/min size ratio) then evens the area sizes out by moving boundary subtrees
between neighbouring areas (rule: ``extods.partition.balance``), and the areas are renumbered.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Literal

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import laplacian
from sklearn.cluster import KMeans, SpectralClustering

from extods.feeder.model import Feeder
from extods.partition.areas import Partition, build_partition, check_assignment
from extods.partition.balance import balance_areas
from extods.partition.graph import FeederTree, PartitionError

AFFINITY_WEIGHT = 100.0
DENSE_EIGEN_LIMIT = 2000  # above this many buses use a sparse eigensolver
Embedding = Literal["njw", "sklearn"]


def affinity_matrix(tree: FeederTree) -> sp.csr_matrix:
    """Symmetric affinity over ``tree.buses``: AFFINITY_WEIGHT for adjacent buses, 0 otherwise."""
    index = {b: i for i, b in enumerate(tree.buses)}
    rows = [index[b] for b in tree.order[1:]]
    cols = [index[tree.parent[b]] for b in tree.order[1:]]
    n = len(tree.buses)
    data = np.full(len(rows), AFFINITY_WEIGHT)
    upper = sp.coo_matrix((data, (rows, cols)), shape=(n, n))
    return (upper + upper.T).tocsr()


def _smallest_eigenvectors(lap: sp.csr_matrix, g: int, seed: int) -> np.ndarray:
    n = lap.shape[0]
    if n <= DENSE_EIGEN_LIMIT:
        _, vecs = np.linalg.eigh(lap.toarray())
        return vecs[:, :g]
    from scipy.sparse.linalg import eigsh

    v0 = np.random.default_rng(seed).uniform(-1.0, 1.0, n)
    # shift-invert just below 0 (L_sym is positive semidefinite), so the smallest ones converge fast
    _, vecs = eigsh(lap.tocsc(), k=g, sigma=-1e-3, which="LM", v0=v0)
    return vecs


def spectral_labels(tree: FeederTree, n_areas: int, *, seed: int = 0, embedding: Embedding = "njw") -> np.ndarray:
    """k-means cluster label (0..n_areas-1) of every bus in ``tree.buses`` order, before any repair."""
    if embedding not in ("njw", "sklearn"):
        raise PartitionError(f"embedding must be 'njw' or 'sklearn' (value {embedding!r})")
    if n_areas >= len(tree.buses):  # one bus per area: the only answer (and ARPACK needs k < n)
        return np.arange(len(tree.buses))
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1):  # BLAS threads fighting over busy cores made this 10-40x slower
        return _cluster(tree, n_areas, seed, embedding)


def _cluster(tree: FeederTree, n_areas: int, seed: int, embedding: Embedding) -> np.ndarray:
    affinity = affinity_matrix(tree)
    if embedding == "sklearn":
        model = SpectralClustering(
            n_clusters=n_areas, affinity="precomputed", assign_labels="kmeans", random_state=seed
        )
        return np.asarray(model.fit_predict(affinity))
    lap = laplacian(affinity, normed=True)
    u = _smallest_eigenvectors(sp.csr_matrix(lap), n_areas, seed)
    peak = np.argmax(np.abs(u), axis=0)
    u = u * np.sign(u[peak, np.arange(u.shape[1])])
    norms = np.linalg.norm(u, axis=1, keepdims=True)
    y = u / np.where(norms > 0, norms, 1.0)
    km = KMeans(n_clusters=n_areas, init="k-means++", n_init=10, random_state=seed)
    return np.asarray(km.fit_predict(y))


def _describe_piece(buses: list[str]) -> str:
    if len(buses) <= 4:
        return "bus" + ("es " if len(buses) > 1 else " ") + ", ".join(repr(b) for b in buses)
    return f"{len(buses)} buses"


def repair_labels(tree: FeederTree, labels: Mapping[str, int], n_areas: int) -> tuple[dict[str, int], list[str]]:
    """Turn cluster labels into ``n_areas`` connected, numbered areas (rule in the module docstring).

    Returns the bus -> area map and the human-readable list of what was moved.
    """
    repairs: list[str] = []
    clusters: dict[int, list[str]] = {}
    for bus in tree.order:
        clusters.setdefault(int(labels[bus]), []).append(bus)
    # 1. split into connected pieces, each named by its root bus
    piece_of: dict[str, str] = {}
    for label, buses in sorted(clusters.items(), key=lambda kv: tree.rank[kv[1][0]]):
        roots = tree.component_roots(buses)
        piece_of.update(roots)
        tops = sorted(set(roots.values()), key=tree.rank.__getitem__)
        if len(tops) > 1:
            sizes = [sum(1 for b in buses if roots[b] == t) for t in tops]
            parts = ", ".join(f"{s} rooted at {t!r}" for s, t in zip(sizes, tops, strict=True))
            repairs.append(f"cluster {label} was not connected: split into {len(tops)} pieces ({parts})")
    pieces: dict[str, list[str]] = {}
    for bus in tree.order:
        pieces.setdefault(piece_of[bus], []).append(bus)
    if len(pieces) < n_areas:
        raise RuntimeError(f"clustering produced only {len(pieces)} areas, {n_areas} were asked for")

    # 2. merge the smallest piece into its best neighbour until n_areas remain
    while len(pieces) > n_areas:
        victim = min(pieces, key=lambda r: (len(pieces[r]), -tree.rank[r]))
        shared: dict[str, int] = {}
        for bus in pieces[victim]:
            for nb, _ in tree.neighbours[bus]:
                other = piece_of[nb]
                if other != victim:
                    shared[other] = shared.get(other, 0) + 1
        target = min(shared, key=lambda r: (-shared[r], tree.rank[r]))
        moved = pieces.pop(victim)
        merged = pieces.pop(target) + moved
        new_root = min(merged, key=tree.rank.__getitem__)
        merged.sort(key=tree.rank.__getitem__)
        pieces[new_root] = merged
        for bus in merged:
            piece_of[bus] = new_root
        repairs.append(
            f"merged {_describe_piece(moved)} (piece rooted at {victim!r}) into the piece rooted at {target!r}"
        )

    # 3. number: source piece is 1, the rest by (size, BFS rank of root)
    source_root = piece_of[tree.source]
    others = sorted((r for r in pieces if r != source_root), key=lambda r: (len(pieces[r]), tree.rank[r]))
    number = {source_root: 1} | {r: i for i, r in enumerate(others, start=2)}
    return {bus: number[piece_of[bus]] for bus in tree.buses}, repairs


def partition_feeder(
    feeder: Feeder,
    n_areas: int,
    *,
    seed: int = 0,
    assignment: Mapping[str, int] | None = None,
    embedding: Embedding = "njw",
    balance: float | None = None,
) -> Partition:
    """Split ``feeder`` into ``n_areas`` connected areas.

    With ``assignment`` (bus -> area number, e.g. from a config) that split is validated and used as
    given (method ``"explicit"``); otherwise spectral clustering with ``seed`` plus the repair
    step (method ``"spectral"``). ``balance`` (max/min size ratio >= 1) adds the size balancing
    step to a spectral partition (method ``"spectral+balance"``, one summary line in ``repairs``).
    Bad input raises ValueError with one line naming bus or area.
    """
    tree = FeederTree.from_feeder(feeder)
    n_bus = len(tree.buses)
    if isinstance(n_areas, bool) or not isinstance(n_areas, int | np.integer) or not 1 <= n_areas <= n_bus:
        raise PartitionError(f"n_areas must be an integer from 1 to {n_bus} (the feeder's bus count), got {n_areas!r}")
    n_areas = int(n_areas)
    if assignment is not None:
        if balance is not None:
            raise PartitionError("balance applies to the spectral partition; an explicit assignment is used as given")
        bus_area = check_assignment(tree, assignment, n_areas)
        return build_partition(feeder, tree, bus_area, method="explicit")
    if n_areas == 1:
        return build_partition(feeder, tree, dict.fromkeys(tree.buses, 1), method="spectral")
    labels = spectral_labels(tree, n_areas, seed=seed, embedding=embedding)
    bus_area, repairs = repair_labels(tree, dict(zip(tree.buses, labels.tolist(), strict=True)), n_areas)
    if balance is None:
        return build_partition(feeder, tree, bus_area, method="spectral", repairs=tuple(repairs))
    result = balance_areas(tree, bus_area, float(balance))
    bus_area, _ = repair_labels(tree, result.bus_area, n_areas)  # connected already: only renumbers
    repairs.append(result.describe(float(balance)))
    return build_partition(feeder, tree, bus_area, method="spectral+balance", repairs=tuple(repairs))
