"""Network and compute impairment models shared by the virtual-time simulator and the live UDP shim.

Pure Python + numpy: no sockets, no clocks, no asyncio. Time is passed in (``now_s``, seconds since
the run started) and randomness comes from a ``numpy.random.Generator`` the caller owns, so a run is
reproducible from its seed. Endpoint 0 is the coordinator and 1..N the agents (area numbers); a link is
one direction (downlink coordinator -> agent, uplink agent -> coordinator)::

    import numpy as np
    from extods.impairment import load_impairment

    imp = load_impairment("configs/impairments/paper-lte.toml")
    rng = np.random.default_rng(7)
    delays_s = imp.link(5, "downlink").transmit(now_s=12.3, rng=rng)   # [] lost, [d] or [d1, d2]
    t_lo_s = imp.compute_model(5).sample(rng)

The file format is documented in docs/impairments.md.
"""

from extods.impairment.distributions import Constant, Distribution, Empirical, LogNormal, Normal, Uniform
from extods.impairment.impairment import Impairment, load_impairment
from extods.impairment.links import (
    DIRECTIONS,
    AreaSettings,
    BurstyLoss,
    Direction,
    LinkModel,
    LinkStats,
    LossModel,
    NoLoss,
    RandomLoss,
    Schedule,
)
from extods.impairment.spec import ImpairmentError

__all__ = [
    "DIRECTIONS",
    "AreaSettings",
    "BurstyLoss",
    "Constant",
    "Direction",
    "Distribution",
    "Empirical",
    "Impairment",
    "ImpairmentError",
    "LinkModel",
    "LinkStats",
    "LogNormal",
    "LossModel",
    "NoLoss",
    "Normal",
    "RandomLoss",
    "Schedule",
    "Uniform",
    "load_impairment",
]
