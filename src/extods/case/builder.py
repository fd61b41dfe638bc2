"""The one place a prepared case becomes a ``CoordinatorMachine``: the simulator, the live runtime, a single
run and a day of continuous operation all build theirs with ``build_coordinator``.

What differs between a simulated and a live machine is a ``MachinePreset`` with a name for each real
difference (``sim_preset``, ``live_preset``): where the configuration ids start (``config_id_base``),
how long the machine waits for agents to register (``register_timeout_s``), and the clock that times
the consensus step (``perf_counter``). What differs between a single run and a day is the session
(``SnapshotSession`` by default, ``extods.protocol.operation.PeriodSession`` for a day) and the
verifier (a day's carries the period's bounds and recomputation).
"""

from __future__ import annotations

import itertools
import secrets
import time
from collections.abc import Callable
from dataclasses import dataclass

from extods.case.bounds import build_verifier
from extods.case.prepared import PreparedCase
from extods.policy.base import ThresholdPolicy
from extods.protocol.coordinator import CoordinatorMachine, CoordinatorSession, CoordinatorSettings
from extods.protocol.verify import Verifier


@dataclass(frozen=True)
class MachinePreset:
    """What a driver sets differently in the machine it drives."""

    name: str  # "sim" | "live"
    config_id_base: int  # the first configuration id
    register_timeout_s: float | None  # None: the machine's default
    perf_counter: Callable[[], float]  # times the consensus step Tcc (the core reads no clock of its own)


def sim_preset(tcc_s: float | None = None) -> MachinePreset:
    """A simulated run: configuration ids from 1 (one coordinator per run), the machine's registration
    timeout, the consensus step timed on this machine or, with ``tcc_s``, exactly ``tcc_s`` each."""
    clock = time.perf_counter if tcc_s is None else fixed_step_clock(tcc_s)
    return MachinePreset("sim", config_id_base=1, register_timeout_s=None, perf_counter=clock)


def live_preset(case: PreparedCase) -> MachinePreset:
    """A live run: configuration ids from a random base (agents still holding a configuration of a previous
    coordinator process never mistake the new one for it), registration waits the case's
    ``network.register_timeout_s``, the consensus step timed by ``time.perf_counter``."""
    return MachinePreset("live", config_id_base=secrets.randbits(48) + 1,
                         register_timeout_s=case.config.network.register_timeout_s, perf_counter=time.perf_counter)


def fixed_step_clock(step_s: float) -> Callable[[], float]:
    """Readings 0, step, 0, step, ...: the coordinator times each consensus as exactly ``step_s``."""
    ticks = itertools.count()
    return lambda: step_s * (next(ticks) % 2)


def coordinator_settings(case: PreparedCase, *, register_timeout_s: float | None = None) -> CoordinatorSettings:
    """The machine settings a case's config asks for (ADMM stopping rule, re-broadcast mode, clock source).

    ``register_timeout_s`` None keeps the machine's default registration timeout.
    """
    cfg = case.config
    extra = {} if register_timeout_s is None else {"register_timeout_s": register_timeout_s}
    max_iter = cfg.aladin.max_iter if cfg.dopf.algorithm == "aladin" else cfg.admm.max_iter
    return CoordinatorSettings(epsilon=cfg.admm.epsilon, max_iter=max_iter,
                               rebroadcast=cfg.protocol.rebroadcast, clock_source=cfg.clock.source, **extra)


def build_coordinator(
    case: PreparedCase,
    policy: ThresholdPolicy,
    preset: MachinePreset,
    *,
    settings: CoordinatorSettings | None = None,
    session: CoordinatorSession | None = None,
    verifier: Verifier | None = None,
) -> CoordinatorMachine:
    """The coordinator machine of a prepared case.

    ``settings`` None: the case's (``coordinator_settings``, with the preset's registration timeout); given
    settings are used as they are. ``session`` None: one solve (``SnapshotSession``). ``verifier`` None:
    the case's (``build_verifier``).
    """
    return CoordinatorMachine(
        payloads=case.payloads,
        pv_phases=case.pv_phases,
        consensus=case.start_consensus(),
        policy=policy,
        settings=settings or coordinator_settings(case, register_timeout_s=preset.register_timeout_s),
        perf_counter=preset.perf_counter,
        config_id_base=preset.config_id_base,
        verifier=verifier if verifier is not None else build_verifier(case),
        session=session,
    )
