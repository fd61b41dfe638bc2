"""The coordinator's phase table, its driver events, the sessions' use of the other components, the one day loop."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from extods.admm.consensus import ADMMMethod, AndersonSettings, ConsensusState
from extods.policy import make_policy
from extods.protocol.events import Registered, SolveEnded
from extods.protocol.operation import PeriodSession
from extods.protocol.phases import TRANSITIONS, Phase, PhaseError, check_transition
from extods.runtime.day import run_sync
from test_protocol import INDEX, TAU0, Driver, start


def test_the_table_lists_every_phase_and_refuses_what_it_does_not_list():
    assert set(TRANSITIONS) == set(Phase)
    assert TRANSITIONS[Phase.DONE] == frozenset()
    assert check_transition(Phase.REGISTERING, Phase.ITERATING) is Phase.ITERATING
    with pytest.raises(PhaseError, match="iterating -> between"):
        check_transition(Phase.ITERATING, Phase.BETWEEN)
    assert Phase.ITERATING == "iterating" and f"{Phase.PERIOD_DATA}" == "period_data"  # the strings stay


def test_a_snapshot_run_queues_registered_then_solve_ended_and_ends_done():
    d = start(make_policy("wait-all"))
    m = d.machine
    registered = m.next_event()
    assert isinstance(registered, Registered) and registered.at == m.started_iterating_at
    assert m.next_event() is None
    with pytest.raises(PhaseError):  # a snapshot machine has no period to begin
        m.enter(Phase.PERIOD_DATA)
    for _ in range(60):
        if m.phase != Phase.ITERATING:
            break
        for a in INDEX:
            d.reply(a, at=d.now + 0.01, gamma=d.broadcasts[a].tau)
    assert m.phase == Phase.FINISHING
    ended = m.next_event()
    assert isinstance(ended, SolveEnded) and ended.outcome.status == "converged"
    m.close(d.now)
    assert m.phase == Phase.DONE and m.close(d.now) == []


def test_a_period_session_waits_between_and_refuses_a_period_while_one_runs():
    session = PeriodSession(fallback="hold")
    d = Driver(make_policy("wait-all"), session=session)
    m = d.machine
    assert m.session is session and session.machine is m
    m.start(0.0)
    with pytest.raises(RuntimeError, match="registering"):
        session.begin_period(0.0, 0, {a: b"" for a in INDEX}, deadline_s=10.0)
    with pytest.raises(ValueError, match="fallback"):
        PeriodSession(fallback="none")


def test_new_period_warm_clears_only_the_acceleration_and_cold_is_a_fresh_start():
    method = ADMMMethod(anderson=AndersonSettings())
    state = ConsensusState.start(INDEX, 50.0, TAU0, method)
    for _ in range(4):
        for a, idx in INDEX.items():
            state.accept(a, state.tau[idx] + 0.1 * (a + 1))
        state.step()
    tau = state.tau.copy()
    assert state.acceleration_counters() != ConsensusState.start(INDEX, 50.0, TAU0, method).acceleration_counters()
    state.new_period()
    np.testing.assert_array_equal(state.tau, tau)  # warm: tau and the duals stay
    state.new_period(cold=True)
    fresh = ConsensusState.start(INDEX, 50.0, TAU0, method)
    np.testing.assert_array_equal(state.tau, TAU0)
    assert all(np.array_equal(state.lams[a], fresh.lams[a]) for a in INDEX)
    assert state.describe() == fresh.describe() and state.k == fresh.k


def test_run_sync_runs_a_coroutine_that_never_suspends_and_refuses_one_that_does():
    async def plain() -> int:
        return 7

    async def suspends() -> None:
        await asyncio.sleep(0)

    assert run_sync(plain()) == 7
    with pytest.raises(RuntimeError, match="suspended"):
        run_sync(suspends())


def test_the_live_adapter_hands_driver_events_to_an_awaiting_task_and_none_once_the_run_ended():
    from extods.net.coordinator import LiveCoordinator
    from extods.wire.keys import make_key

    async def scenario():
        d = Driver(make_policy("wait-all"))
        node = LiveCoordinator(d.machine, {a: make_key() for a in INDEX})
        await node.start("127.0.0.1", 0)
        waiting = asyncio.ensure_future(node.next_event(Registered))
        await asyncio.sleep(0)
        assert not waiting.done()
        d.machine.emit(SolveEnded(1.0, None))  # another kind: skipped
        d.machine.emit(Registered(2.0))
        node.act([])  # what any datagram or timer does: the machine's events go to the waiter
        got = await asyncio.wait_for(waiting, 5.0)
        later = asyncio.ensure_future(node.next_event(Registered))
        await asyncio.sleep(0)
        node.abort("test over")
        ended = await asyncio.wait_for(later, 5.0)
        await node.close(flush_s=0.0)
        return got, ended

    got, ended = asyncio.run(scenario())
    assert got == Registered(2.0) and ended is None
