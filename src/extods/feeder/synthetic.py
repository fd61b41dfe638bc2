"""Random radial feeders of any size, for tests and benchmarks of the partition at scale.

A real feeder is a trunk with long laterals, not a bushy random tree: each new bus hangs off the
previous bus with probability ``chain_prob`` (a line continues) and off a uniformly chosen earlier
bus otherwise (a lateral starts). All buses are three-phase, every branch a short identical line,
every third bus carries a small wye load. The result is a valid feeder file object
(``extods.feeder.model.Feeder``), a pure function of its arguments.
"""

from __future__ import annotations

import numpy as np

from extods.feeder.model import Branch, Bus, Feeder, Load, Source

_R_OHM = [[0.05, 0.02, 0.02], [0.02, 0.05, 0.02], [0.02, 0.02, 0.05]]
_X_OHM = [[0.10, 0.04, 0.04], [0.04, 0.10, 0.04], [0.04, 0.04, 0.10]]


def random_parents(n_buses: int, *, seed: int = 0, chain_prob: float = 0.8) -> np.ndarray:
    """``parent[i]`` (< i) of every bus i >= 1 of a random rooted tree on ``n_buses`` buses; parent[0] = -1."""
    if n_buses < 1:
        raise ValueError(f"n_buses must be at least 1 (value {n_buses!r})")
    if not 0.0 <= chain_prob <= 1.0:
        raise ValueError(f"chain_prob must lie in [0, 1] (value {chain_prob!r})")
    rng = np.random.default_rng(seed)
    parent = np.full(n_buses, -1, dtype=np.int64)
    chain = rng.random(n_buses) < chain_prob
    for i in range(1, n_buses):
        parent[i] = i - 1 if chain[i] else int(rng.integers(0, i))
    return parent


def random_radial_feeder(n_buses: int, *, seed: int = 0, chain_prob: float = 0.8, name: str | None = None) -> Feeder:
    """A radial feeder of ``n_buses`` three-phase buses (bus ``b0`` is the source), see the module docstring."""
    parent = random_parents(n_buses, seed=seed, chain_prob=chain_prob)
    phases = ["a", "b", "c"]
    buses = [Bus(name=f"b{i}", phases=phases, base_kv=12.47) for i in range(n_buses)]
    branches = [
        Branch(name=f"l{i}", from_bus=f"b{parent[i]}", to_bus=f"b{i}", phases=phases, r_ohm=_R_OHM, x_ohm=_X_OHM)
        for i in range(1, n_buses)
    ]
    loads = [
        Load(name=f"ld{i}", bus=f"b{i}", phases=phases, kw=[5.0, 5.0, 5.0], kvar=[2.0, 2.0, 2.0])
        for i in range(3, n_buses, 3)
    ]
    return Feeder(
        name=name or f"synthetic{n_buses}",
        source=Source(bus="b0"),
        buses=buses,
        branches=branches,
        loads=loads,
    )
