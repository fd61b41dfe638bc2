"""Partitioning a feeder into connected areas joined by tie lines, and the variables ties share.

``partition_feeder`` clusters the feeder graph spectrally (or takes an explicit bus -> area map),
repairs clusters that came out disconnected (rule: ``extods.partition.spectral``), numbers the
areas (1 = the source's area, the rest by ascending size) and derives the tie lines.
``shared_keys`` / ``area_shared_index`` / ``area_shared_keys`` give the consensus entries in a fixed
global order (see ``extods.partition.areas``).
"""

from extods.partition.areas import (
    Area,
    Partition,
    SharedKey,
    Tie,
    area_shared_index,
    area_shared_keys,
    shared_keys,
)
from extods.partition.graph import FeederTree, PartitionError
from extods.partition.spectral import partition_feeder

__all__ = [
    "Area",
    "FeederTree",
    "Partition",
    "PartitionError",
    "SharedKey",
    "Tie",
    "area_shared_index",
    "area_shared_keys",
    "partition_feeder",
    "shared_keys",
]
