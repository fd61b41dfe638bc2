"""The coordinator's settings, shared by its components (``extods.protocol.coordinator``)."""

from __future__ import annotations

from dataclasses import dataclass, field

from extods.protocol.handshake import HandshakeSettings


@dataclass(frozen=True)
class CoordinatorSettings:
    epsilon: float = 1e-4
    max_iter: int = 1000
    register_timeout_s: float = 30.0
    chunk_retransmit_s: float = 0.3
    chunk_window: int = 32
    ready_prompt_s: float = 1.0  # every chunk acked, agent not ready yet: resend one chunk this often
    handshake: HandshakeSettings = field(default_factory=HandshakeSettings)
    probes: int = 4
    probe_interval_s: float = 0.01
    probe_timeout_s: float = 2.0
    final_retransmit_s: float = 0.3
    final_timeout_s: float = 3.0
    # while a window is open, an overdue area gets the broadcast again (ARQ; a lost datagram then costs
    # about one retransmission timeout instead of the rest of a long window such as wait-all's ceiling)
    rebroadcast_factor: float = 3.0  # timeout = factor x the area's recent median D ...
    rebroadcast_min_s: float = 0.25  # ... but at least this
    rebroadcast_initial_s: float = 1.0  # before any D was measured
    rebroadcast: str = "wait-all"  # re-broadcast under: "wait-all" (that policy only), "always", "never"
    # how dD and dU are split: "estimated" (the NTP-style offset filter: only up to the path asymmetry) or
    # "system" (the agents' clocks are trusted to agree with the coordinator's: one way, offset 0)
    clock_source: str = "estimated"
