"""The one place a prepared case becomes a ``CoordinatorMachine``: the simulator and the live runtime
both build theirs here, so that the two drive the same machine set up the same way.

What differs between the two is explicit here, not hidden in two constructors: where the
configuration ids start (``config_id_base``), how long the machine waits for agents to register
(``register_timeout_s``), and the clock that times the consensus step (``perf_counter``).
"""

from __future__ import annotations

from collections.abc import Callable

from extods.case.bounds import build_verifier
from extods.case.prepared import PreparedCase
from extods.policy.base import ThresholdPolicy
from extods.protocol.coordinator import CoordinatorMachine, CoordinatorSettings


def coordinator_settings(case: PreparedCase, *, register_timeout_s: float | None = None) -> CoordinatorSettings:
    """The machine settings a case's config asks for (ADMM stopping rule, re-broadcast mode, clock source).

    ``register_timeout_s`` None keeps the machine's default registration timeout.
    """
    cfg = case.config
    extra = {} if register_timeout_s is None else {"register_timeout_s": register_timeout_s}
    return CoordinatorSettings(epsilon=cfg.admm.epsilon, max_iter=cfg.admm.max_iter,
                               rebroadcast=cfg.protocol.rebroadcast, clock_source=cfg.clock.source, **extra)


def build_coordinator(
    case: PreparedCase,
    policy: ThresholdPolicy,
    *,
    config_id_base: int,
    register_timeout_s: float | None,
    perf_counter: Callable[[], float],
    settings: CoordinatorSettings | None = None,
) -> CoordinatorMachine:
    """The coordinator machine of a prepared case.

    ``settings`` None: the case's (``coordinator_settings``, with ``register_timeout_s``); given
    settings are used as they are. ``perf_counter`` times the consensus step Tcc (the core reads no
    clock of its own).
    """
    return CoordinatorMachine(
        payloads=case.payloads,
        pv_phases=case.pv_phases,
        consensus=case.start_consensus(),
        policy=policy,
        settings=settings or coordinator_settings(case, register_timeout_s=register_timeout_s),
        perf_counter=perf_counter,
        config_id_base=config_id_base,
        verifier=build_verifier(case),
    )
