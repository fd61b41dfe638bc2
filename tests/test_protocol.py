"""The sans-IO coordinator and agent machines driven by hand with a fake clock."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from extods.admm.consensus import ConsensusState
from extods.policy import make_policy
from extods.protocol.agent import AgentMachine
from extods.protocol.coordinator import CoordinatorMachine, CoordinatorSettings
from extods.protocol.events import BuildArea, OpenSession, Reply, Send, StartSolve, Stop
from extods.wire.codec import padded_hello
from extods.wire.messages import (
    Broadcast,
    Challenge,
    ClockProbe,
    ClockReply,
    ConfigAck,
    ConfigChunk,
    FinalSetpoints,
    Hello,
    Hello2,
    LocalUpdate,
    SetpointsAck,
    Shutdown,
)

# two areas share two entries; area 1 also holds entry 2 alone... keep it simple: both hold 0 and 1
INDEX = {1: np.array([0, 1]), 2: np.array([0, 1])}
TAU0 = np.array([1.0, 0.5])


def sends(actions, kind=None):
    return [a for a in actions if isinstance(a, Send) and (kind is None or isinstance(a.message, kind))]


def join(m, now, area, nonce=bytes(16), addr=("agent", 1)):
    """The version 2 handshake of ``area`` with machine ``m``: the actions answering its Hello2."""
    hello = padded_hello(area, nonce, "t")
    replies = [a for a in m.on_handshake(now, area, hello, addr=addr, size=128) if isinstance(a, Reply)]
    assert len(replies) == 1 and isinstance(replies[0].message, Challenge) and replies[0].addr == addr
    c = replies[0].message
    return m.on_handshake(now, area, Hello2(c.nonce_a, c.nonce_c, c.cookie), addr=addr, size=97)


class Driver:
    """Brings a coordinator through registration with agents whose clocks run ``offsets`` ahead."""

    def __init__(self, policy, *, offsets=None, settings=None, payload_size=3000, session=None):
        self.offsets = offsets or {1: 0.0, 2: 0.0}
        self.machine = CoordinatorMachine(
            payloads={a: bytes(range(256)) * (payload_size // 256) for a in INDEX},
            pv_phases={1: (("pv1", "a"),), 2: ()},
            consensus=ConsensusState.start(INDEX, 50.0, TAU0),
            policy=policy,
            settings=settings or CoordinatorSettings(epsilon=1e-9, max_iter=50),
            perf_counter=(1e-4 * k for k in itertools.count()).__next__,
            session=session,
        )
        self.now = 0.0
        self.broadcasts: dict[int, Broadcast] = {}

    def register(self, rtt_s: float = 0.01) -> list:
        m = self.machine
        m.start(self.now)
        out = []
        for a in INDEX:
            chunks = sends(join(m, self.now, a), ConfigChunk)
            assert chunks, "the coordinator answers a Hello2 with configuration chunks"
            while chunks:
                received = tuple(range(max(c.message.index for c in chunks) + 1))
                done = len(received) == chunks[0].message.count
                acts = m.on_message(self.now, a, ConfigAck(chunks[0].message.config_id, received, ready=done))
                chunks = sends(acts, ConfigChunk)
                out += acts
        # answer probes until iterations begin
        for _ in range(20):
            for act in sends(out, ClockProbe):
                t1 = act.message.t1
                t2 = t1 + rtt_s / 2 + self.offsets[act.to]
                out_reply = m.on_message(self.now + rtt_s, act.to, ClockReply(t1, t2, t2))
                out += out_reply
            out = [a for a in out if not (isinstance(a, Send) and isinstance(a.message, ClockProbe))]
            if m.phase == "iterating":
                break
            self.now += 0.011
            out += m.on_timer(self.now)
        assert m.phase == "iterating"
        return out

    def collect_broadcasts(self, actions) -> None:
        for s in sends(actions, Broadcast):
            self.broadcasts[s.to] = s.message

    def reply(self, area: int, *, at: float, t_lo: float = 0.02, gamma=None, dd: float = 0.005, status="Solved"):
        """Area's update for its newest broadcast, arriving at coordinator time ``at``."""
        b = self.broadcasts[area]
        off = self.offsets[area]
        t2 = b.t1 + dd + off
        t3 = t2 + t_lo
        self.now = at
        # by default the area moves a little off tau, so the run keeps iterating
        g = np.asarray(b.tau) + 1e-3 if gamma is None else np.asarray(gamma, dtype=float)
        msg = LocalUpdate(
            iteration=b.iteration,
            gamma=g,
            t2=t2,
            t3=t3,
            t_lo_s=t_lo,
            status=status,
            objective=0.1,
            pv=np.array([1.0, 2.0]) if area == 1 else np.zeros(0),
        )
        acts = self.machine.on_message(at, area, msg)
        self.collect_broadcasts(acts)
        return acts

    def timer(self, at: float):
        self.now = at
        acts = self.machine.on_timer(at)
        self.collect_broadcasts(acts)
        return acts


def start(policy, **kw) -> Driver:
    d = Driver(policy, **kw)
    d.collect_broadcasts(d.register())
    return d


def test_registration_chunks_are_windowed_and_every_area_is_configured():
    d = Driver(make_policy("static", threshold_s=0.2), payload_size=200_000)
    d.machine.start(0.0)
    acts = join(d.machine, 0.0, 1)
    assert isinstance(acts[0], OpenSession) and acts[0].addr == ("agent", 1)
    chunks = sends(acts, ConfigChunk)
    assert len(chunks) == d.machine.settings.chunk_window  # not all ~180 at once
    assert chunks[0].message.count > d.machine.settings.chunk_window
    assert d.machine.missing_areas() == [1, 2]


def test_registration_timeout_names_missing_areas():
    d = Driver(make_policy("wait-all"), settings=CoordinatorSettings(register_timeout_s=5.0))
    d.machine.start(0.0)
    join(d.machine, 0.0, 1)
    acts = d.machine.on_timer(5.0)
    assert d.machine.outcome.status == "registration_timeout"
    assert "area(s) 1, 2" in d.machine.outcome.message
    assert any(isinstance(a, Stop) for a in acts)


def test_static_deadline_is_broadcast_time_plus_threshold():
    d = start(make_policy("static", threshold_s=0.2))
    t_send = d.now
    assert d.machine.next_deadline() == pytest.approx(t_send + 0.2)  # shorter than any re-broadcast timeout
    assert d.timer(t_send + 0.2 - 1e-6) == []
    assert d.machine.k == 0
    acts = d.timer(t_send + 0.2)
    assert sends(acts, Broadcast), "next iteration broadcast right after the window"
    rec = d.machine.drain_records()[0][0]
    assert rec.k == 0 and rec.threshold_s == 0.2 and rec.d_k_s == pytest.approx(0.2)


def test_wait_all_re_broadcasts_with_back_off_then_closes_at_its_ceiling():
    d = start(make_policy("wait-all"))
    t_send = d.now
    times, resent = [], []
    while d.machine.k == 0:
        at = d.machine.next_deadline()
        times.append(round(at - t_send, 6))
        acts = d.timer(at)
        resent.append(sorted(s.to for s in sends(acts, Broadcast) if s.message.iteration == 0))
    # nothing measured yet: first retry after 1 s, then the gap doubles; the window ends at the 30 s ceiling
    assert times == [1.0, 3.0, 7.0, 15.0, 30.0]
    assert resent[:4] == [[1, 2]] * 4
    assert d.machine.statistics().area(1).rebroadcasts == 4
    rec = d.machine.drain_records()[0][0]
    assert rec.threshold_s == 30.0 and rec.d_k_s == pytest.approx(30.0)


def test_a_lost_update_costs_one_retransmission_not_the_whole_wait_all_window():
    d = start(make_policy("wait-all"))
    t0 = d.now
    d.reply(1, at=t0 + 0.05)
    # area 2's update is lost; the coordinator asks again after 1 s and the repeated answer arrives
    acts = d.timer(t0 + 1.0)
    assert [s.to for s in sends(acts, Broadcast)] == [2]
    d.reply(2, at=t0 + 1.02)
    assert d.machine.k == 1
    its, ars = d.machine.drain_records()
    assert its[0].d_k_s == pytest.approx(1.02)
    assert [a.outcome for a in ars if a.area == 2] == ["on_time"]
    # Karn's rule: the exchange is no delay sample (its RTT would hold the retransmission timeout)
    s2 = d.machine.recorder.tallies[2]
    assert s2.ambiguous == 1 and s2.rtt.n == 0 and d.machine.recorder.tallies[1].rtt.n == 1
    assert d.machine.statistics().area(2).delay_samples_skipped == 1


def test_static_window_ends_early_when_everyone_is_in():
    d = start(make_policy("static", threshold_s=0.5))
    t0 = d.now
    d.reply(1, at=t0 + 0.05)
    assert d.machine.k == 0
    acts = d.reply(2, at=t0 + 0.08)
    assert sends(acts, Broadcast) and d.machine.k == 1
    its, ars = d.machine.drain_records()
    assert its[0].d_k_s == pytest.approx(0.08)
    assert [a.outcome for a in ars] == ["on_time", "on_time"]


def test_late_update_is_measured_not_used_and_stale_gamma_is_reused():
    d = start(make_policy("static", threshold_s=0.1))
    t0 = d.now
    d.reply(1, at=t0 + 0.03, gamma=[1.01, 0.6])
    held_2 = d.machine.consensus.gammas[2].copy()
    d.timer(t0 + 0.1)  # area 2 missed the window
    assert d.machine.k == 1
    # area 2's update for iteration 0 arrives during iteration 1, with a gamma that would move tau a lot
    b0 = Broadcast(iteration=0, tau=TAU0, lam=np.zeros(2), t1=t0)
    d.broadcasts[2] = b0
    d.reply(2, at=t0 + 0.15, gamma=[5.0, 5.0], t_lo=0.12)
    s2 = d.machine.statistics().area(2)
    assert s2.late == 1 and s2.on_time == 0
    np.testing.assert_array_equal(d.machine.consensus.gammas[2], held_2)  # not used
    _, ars = d.machine.drain_records()
    late = [a for a in ars if a.area == 2]
    assert (
        late[0].outcome == "late" and late[0].rtt_s == pytest.approx(0.15 - 0.12) and late[0].d_s == pytest.approx(0.15)
    )


def test_lost_update_is_counted_when_a_newer_one_arrives():
    d = start(make_policy("static", threshold_s=0.1))
    t0 = d.now
    d.reply(1, at=t0 + 0.02)
    d.timer(t0 + 0.1)  # area 2 silent in iteration 0
    t1 = d.now
    d.reply(1, at=t1 + 0.02)
    d.reply(2, at=t1 + 0.05)  # area 2 answers iteration 1: iteration 0's update is lost
    assert d.machine.statistics().area(2).lost == 1
    _, ars = d.machine.drain_records()
    assert ("lost", 0, 2) in [(a.outcome, a.k, a.area) for a in ars]


def test_failed_solve_keeps_previous_gamma():
    d = start(make_policy("static", threshold_s=0.1))
    t0 = d.now
    before = d.machine.consensus.gammas[1].copy()
    d.reply(1, at=t0 + 0.02, gamma=[np.nan, np.nan], status="PrimalInfeasible")
    np.testing.assert_array_equal(d.machine.consensus.gammas[1], before)
    assert d.machine.statistics().area(1).solve_failed == 1


def test_clock_offset_recovered_within_a_millisecond_and_delays_split():
    d = start(make_policy("static", threshold_s=0.5), offsets={1: 2.5, 2: -0.7})
    for _ in range(10):
        t0 = d.now
        d.reply(1, at=t0 + 0.030, dd=0.012, t_lo=0.010)  # uplink 8 ms
        d.reply(2, at=t0 + 0.040, dd=0.010, t_lo=0.010)  # uplink 20 ms
    est1 = d.machine.clock.offset(1).offset_s
    est2 = d.machine.statistics().area(2).clock_offset_s
    assert abs(est1 - 2.5) < 1e-3 and abs(est2 + 0.7) < 1e-3
    _, ars = d.machine.drain_records()
    last1 = [a for a in ars if a.area == 1][-1]
    assert last1.rtt_s == pytest.approx(0.020)
    assert last1.dd_s + last1.du_s == pytest.approx(last1.rtt_s)
    # the probes (symmetric paths) pinned the offset, so the asymmetric split comes out right
    assert last1.dd_s == pytest.approx(0.012, abs=1e-6) and last1.du_s == pytest.approx(0.008, abs=1e-6)


def test_dynamic_threshold_moves_every_batch_from_p90_of_slowest_area():
    policy = make_policy("dynamic", thr0_s=0.5, batch=5, percentile=90, alpha=1.0, beta=1.0)
    d = start(policy)
    rtts, tlos = [], []
    for k in range(10):
        assert d.machine.k == k
        t0 = d.now
        rtt2, tlo2 = 0.02 + 0.01 * (k % 5), 0.05 + 0.002 * k
        if k < 5:
            rtts.append(rtt2)
            tlos.append(tlo2)
        d.reply(1, at=t0 + 0.02, dd=0.005, t_lo=0.01)
        d.reply(2, at=t0 + rtt2 + tlo2, dd=rtt2 / 2, t_lo=tlo2)
        if d.machine.k == k:  # area 2 was late for the tighter threshold: the window closes on time
            d.timer(d.machine.next_deadline())
        its, _ = d.machine.drain_records()
        if k < 5:
            assert its[-1].threshold_s == 0.5
        if k == 5:
            want = np.percentile(rtts, 90) + np.percentile(tlos, 90)
            assert its[-1].threshold_s == pytest.approx(want, abs=1e-9)


def test_finishing_sends_setpoints_then_shutdown():
    d = start(make_policy("static", threshold_s=0.2), settings=CoordinatorSettings(epsilon=1.0, max_iter=5))
    t0 = d.now
    d.reply(1, at=t0 + 0.01)
    acts = d.reply(2, at=t0 + 0.02)  # residuals < 1 at once: converged
    finals = sends(acts, FinalSetpoints)
    assert d.machine.phase == "finishing" and len(finals) == 2
    assert finals[0].message.setpoints == (("pv1", "a", 1.0, 2.0),) and finals[0].message.converged
    d.machine.on_message(d.now, 1, SetpointsAck(count=1))
    acts = d.machine.on_message(d.now, 2, SetpointsAck(count=0))
    assert sends(acts, Shutdown) and any(isinstance(a, Stop) for a in acts)
    assert d.machine.done and d.machine.outcome.status == "converged"


# -- agent --------------------------------------------------------------------------------------
NONCE_A = bytes(range(16))


def joined_agent(offset: float = 0.0) -> AgentMachine:
    agent = AgentMachine(3, nonce=NONCE_A, wall_minus_mono_s=offset)
    hello = agent.start(0.0)[0].message
    assert isinstance(hello, Hello) and hello.nonce == NONCE_A
    acts = agent.on_message(0.0, Challenge(NONCE_A, b"c" * 16, b"k" * 16))
    assert acts[0] == OpenSession(0, NONCE_A, b"c" * 16)
    assert acts[1].message == Hello2(NONCE_A, b"c" * 16, b"k" * 16) and agent.state == "joining"
    return agent


def configured_agent(offset: float = 0.0) -> AgentMachine:
    agent = joined_agent(offset)
    acts = agent.on_message(0.0, ConfigChunk(config_id=9, index=0, count=1, data=b"xyz"))
    assert any(isinstance(a, BuildArea) and a.payload == b"xyz" for a in acts)
    ack = acts[0].message
    assert isinstance(ack, ConfigAck) and ack.received == (0,) and not ack.ready
    acts = agent.area_built(0.0, ok=True)
    assert agent.state == "ready"
    assert acts[0].message == ConfigAck(9, (0,), ready=True), "ready only once built and solved once"
    return agent


def test_agent_answers_only_the_newest_broadcast():
    agent = configured_agent()
    bc = [Broadcast(iteration=k, tau=np.full(2, k), lam=np.zeros(2), t1=0.0) for k in range(4)]
    acts = agent.on_message(1.0, bc[0])
    assert [a.iteration for a in acts if isinstance(a, StartSolve)] == [0]
    for k in (1, 2, 3):  # arrive while busy
        assert agent.on_message(1.0 + 0.01 * k, bc[k]) == []
    acts = agent.solve_finished(1.1, gamma=np.zeros(2), objective=0.0, status="Solved", t_lo_s=0.1)
    updates = [a.message for a in acts if isinstance(a, Send) and isinstance(a.message, LocalUpdate)]
    assert [u.iteration for u in updates] == [0]
    started = [a.iteration for a in acts if isinstance(a, StartSolve)]
    assert started == [3], "iterations 1 and 2 were overtaken and are never solved"
    assert agent.counters["overtaken"] == 2
    # an old broadcast arriving late is dropped
    assert agent.on_message(1.2, bc[2]) == []
    assert agent.counters["stale_iteration"] == 1


def test_agent_stamps_with_its_own_clock_and_reports_t_lo():
    agent = configured_agent(offset=2.5)
    agent.on_message(10.0, Broadcast(iteration=0, tau=np.ones(2), lam=np.zeros(2), t1=9.99))
    acts = agent.solve_finished(10.25, gamma=np.ones(2), objective=0.3, status="Solved", t_lo_s=0.25)
    u = next(a.message for a in acts if isinstance(a, Send))
    assert u.t2 == pytest.approx(12.5) and u.t3 == pytest.approx(12.75) and u.t_lo_s == 0.25
    reply = agent.on_message(11.0, ClockProbe(t1=10.99))[0].message
    assert reply.t1 == 10.99 and reply.t2 == pytest.approx(13.5)


def test_agent_takes_only_challenges_of_its_own_nonce_and_only_when_it_asked():
    agent = AgentMachine(3, nonce=NONCE_A)
    agent.start(0.0)
    assert agent.on_message(0.1, Challenge(bytes(16), b"c" * 16, b"k" * 16)) == []  # an old attempt's
    assert agent.counters["unexpected_challenge"] == 1 and agent.state == "unregistered"
    agent = configured_agent()
    agent.on_message(1.0, Broadcast(iteration=0, tau=np.ones(2), lam=np.zeros(2), t1=0.0))
    assert agent.on_message(1.1, Challenge(NONCE_A, b"d" * 16, b"k" * 16)) == []  # in a session: not asked
    assert agent.state == "busy"
    agent.on_timer(agent.next_deadline())  # silent: says Hello, a Challenge is welcome now ...
    assert agent.on_message(20.0, Challenge(NONCE_A, b"c" * 16, b"k" * 16)) == []  # ... but not the open one's
    assert agent.counters["repeated_challenge"] == 1 and agent.sessions == 1


def test_agent_gives_up_a_silent_join_and_says_hello_again():
    agent = joined_agent()
    sent = []
    now = 0.0
    for _ in range(agent.hello2_tries + 1):
        now = agent.next_deadline()
        sent += [a.message for a in agent.on_timer(now) if isinstance(a, Send)]
    assert [type(m) for m in sent] == [Hello2] * (agent.hello2_tries - 1) + [Hello, Hello][: 2]
    assert agent.state == "unregistered" and agent.counters["join_timeout"] == 1


def test_agent_adopts_a_new_configuration_of_its_session():
    agent = configured_agent()
    acts = agent.on_message(2.0, ConfigChunk(config_id=10, index=0, count=1, data=b"new"))
    assert agent.state == "building" and any(isinstance(a, BuildArea) for a in acts)


def test_agent_says_hello_again_when_the_coordinator_falls_silent():
    agent = configured_agent()
    agent.on_message(1.0, Broadcast(iteration=0, tau=np.ones(2), lam=np.zeros(2), t1=0.0))
    deadline = agent.next_deadline()
    assert deadline == pytest.approx(1.0 + agent.silence_s)
    acts = agent.on_timer(deadline)
    assert isinstance(acts[0].message, Hello)


def test_agent_applies_final_setpoints_and_stops():
    agent = configured_agent()
    acts = agent.on_message(1.0, FinalSetpoints(converged=True, setpoints=(("pv", "a", 1.0, -2.0),)))
    assert agent.last_setpoints.setpoints == (("pv", "a", 1.0, -2.0),)
    assert any(isinstance(a, Send) and isinstance(a.message, SetpointsAck) for a in acts)
    acts = agent.on_message(1.1, Shutdown(reason="converged"))
    assert isinstance(acts[-1], Stop) and agent.state == "done"


def test_lost_probe_replies_are_retried_by_the_timer_not_stalled():
    d = Driver(make_policy("static", threshold_s=0.2))
    m = d.machine
    m.start(0.0)
    for a in INDEX:  # configure both areas, ignore (lose) every probe
        chunks = sends(join(m, 0.0, a), ConfigChunk)
        received = tuple(range(chunks[0].message.count))
        m.on_message(0.0, a, ConfigAck(chunks[0].message.config_id, received, ready=True))
    now = 0.0
    probes = []
    for _ in range(500):
        now = m.next_deadline()
        assert now is not None and now < m.settings.register_timeout_s, "the machine must not wait for the timeout"
        probes += sends(m.on_timer(now), ClockProbe)
        if len(probes) > 2 * m.settings.probes * len(INDEX):
            break
    assert len(probes) > 2 * m.settings.probes * len(INDEX), "probes were sent again after the probe timeout"


def test_agent_takes_a_repeated_config_id_from_a_new_session_as_new():
    agent = configured_agent()
    agent.on_timer(agent.next_deadline())  # silent: Hello again, so a Challenge is welcome
    acts = agent.on_message(5.0, Challenge(NONCE_A, b"n" * 16, b"k" * 16))
    assert isinstance(acts[0], OpenSession) and agent.state == "joining" and agent.sessions == 2
    acts = agent.on_message(5.1, ConfigChunk(config_id=9, index=0, count=1, data=b"xyz"))
    assert any(isinstance(a, BuildArea) for a in acts)


def test_agent_answers_a_repeated_broadcast_from_its_last_update():
    agent = configured_agent()
    b = Broadcast(iteration=0, tau=np.ones(2), lam=np.zeros(2), t1=0.0)
    agent.on_message(1.0, b)
    assert agent.on_message(1.05, b) == []  # still solving: the answer will come
    first = agent.solve_finished(1.1, gamma=np.ones(2), objective=0.0, status="Solved", t_lo_s=0.1)[0].message
    again = agent.on_message(2.0, b)
    assert len(again) == 1 and again[0].message == first, "the same update, no new solve"
    assert agent.counters["repeat_answered"] == 1 and agent.counters["repeat_busy"] == 1


# -- version 2 handshake and readiness ----------------------------------------------------------
def _challenge(m, now, area=1, nonce=bytes(16), addr=("agent", 1), size=128):
    acts = m.on_handshake(now, area, padded_hello(area, nonce, "t"), addr=addr, size=size)
    return [a for a in acts if isinstance(a, Reply)]


def test_a_hello_earns_one_small_challenge_and_no_state():
    d = Driver(make_policy("wait-all"))
    d.machine.start(0.0)
    assert _challenge(d.machine, 0.0, size=127) == []  # unpadded: no answer at all
    assert d.machine.counters["short_hello"] == 1
    replies = _challenge(d.machine, 0.0)
    assert len(replies) == 1 and replies[0].addr == ("agent", 1)
    assert d.machine.missing_areas() == [1, 2] and not d.machine.config.areas[1].registered  # nothing kept


def test_challenges_are_rate_limited_per_area():
    d = Driver(make_policy("wait-all"))
    d.machine.start(0.0)
    burst = d.machine.settings.handshake.challenge_burst
    answered = sum(len(_challenge(d.machine, 0.0, nonce=bytes([i]) * 16)) for i in range(50))
    assert answered == burst and d.machine.counters["challenge_rate_limited"] == 50 - burst
    assert len(_challenge(d.machine, 0.0, area=2)) == 1  # another area has its own budget
    assert len(_challenge(d.machine, 1.0)) == 1  # tokens come back with time


def test_hello2_opens_a_session_only_with_a_fresh_cookie_for_its_own_address():
    d = Driver(make_policy("wait-all"))
    m = d.machine
    m.start(0.0)
    c = _challenge(m, 0.0)[0].message
    hello2 = Hello2(c.nonce_a, c.nonce_c, c.cookie)
    assert m.on_handshake(0.1, 1, hello2, addr=("elsewhere", 9), size=97) == []  # cookie bound to the address
    assert m.on_handshake(0.1, 1, Hello2(c.nonce_a, c.nonce_c, bytes(16)), addr=("agent", 1), size=97) == []
    assert m.counters["bad_cookie"] == 2 and not m.config.areas[1].registered
    acts = m.on_handshake(0.2, 1, hello2, addr=("agent", 1), size=97)
    assert isinstance(acts[0], OpenSession) and sends(acts, ConfigChunk)
    # the agent repeats its Hello2: the same session, no second configuration (resends are rate-limited)
    config_id = m.config.areas[1].config_id
    assert m.on_handshake(0.25, 1, hello2, addr=("agent", 1), size=97) == []
    assert m.config.areas[1].config_id == config_id
    # a new session of the same area, then the old Hello2 again (a replay): refused
    c2 = _challenge(m, 1.0, nonce=b"n" * 16)[0].message
    assert isinstance(m.on_handshake(1.0, 1, Hello2(c2.nonce_a, c2.nonce_c, c2.cookie), addr=("agent", 1),
                                     size=97)[0], OpenSession)
    assert m.on_handshake(1.1, 1, hello2, addr=("agent", 1), size=97) == []
    assert m.counters["replayed_hello2"] == 1 and m.counters["reregistered"] == 1
    # a cookie two epochs old is dead even if its nonce was never used
    c3 = _challenge(m, 2.0, nonce=b"o" * 16)[0].message
    late = 2.0 + 2 * m.settings.handshake.cookie_epoch_s
    assert m.on_handshake(late, 1, Hello2(c3.nonce_a, c3.nonce_c, c3.cookie), addr=("agent", 1), size=97) == []


def test_a_hello2_from_another_coordinator_process_is_refused():
    first, second = Driver(make_policy("wait-all")).machine, Driver(make_policy("wait-all")).machine
    first.start(0.0)
    second.start(0.0)
    c = _challenge(first, 0.0)[0].message
    assert second.on_handshake(0.1, 1, Hello2(c.nonce_a, c.nonce_c, c.cookie), addr=("agent", 1), size=97) == []
    assert second.counters["bad_cookie"] == 1


def test_iterations_wait_for_every_area_to_be_ready():
    d = Driver(make_policy("wait-all"))
    m = d.machine
    m.start(0.0)
    for a in INDEX:
        chunks = sends(join(m, 0.0, a), ConfigChunk)
        count = chunks[0].message.count
        m.on_message(0.0, a, ConfigAck(chunks[0].message.config_id, tuple(range(count)), ready=False))
    assert m.missing_areas() == [1, 2] and m.phase == "registering"
    prompt = sends(m.on_timer(m.next_deadline()), ConfigChunk)  # all acked, not ready: one chunk as a prompt
    assert len(prompt) == len(INDEX)
    acts = m.on_message(1.5, 1, ConfigAck(m.config.areas[1].config_id, tuple(range(count)), ready=True))
    assert sends(acts, ClockProbe) and m.missing_areas() == [2]
    acts = m.on_timer(m.settings.register_timeout_s)
    assert m.outcome.status == "registration_timeout" and "area(s) 2" in m.outcome.message


def test_qp_in_the_payload_matches_the_agent_model_and_a_different_one_is_refused():
    from extods.area.payload import QPMismatch, build_problem, parse_payload
    from extods.area.worker import AreaWorker
    from extods.case.config import load_config
    from extods.case.prepared import prepare_case
    from extods.protocol.area_qp import qp_section
    from test_sim import DEFAULT

    case = prepare_case(load_config(DEFAULT))
    payload = case.payloads[2]
    config = parse_payload(payload)
    problem = build_problem(config)
    qp = config.payload.qp
    assert qp.n == problem.model.n_vars and np.array_equal(qp.shared, problem.shared_index)
    assert [p[0] for p in qp.pv_phases] == [pv for pv, _ in case.pv_phases[2]]
    import dataclasses

    import msgpack

    body = msgpack.unpackb(payload, raw=False)
    bad_qp = dataclasses.replace(config.payload.qp, q0=config.payload.qp.q0 + 1e-3)
    body["qp"] = qp_section(bad_qp)
    with pytest.raises(QPMismatch, match="field q0"):
        build_problem(parse_payload(msgpack.packb(body, use_bin_type=True)))
    error = AreaWorker().build(msgpack.packb(body, use_bin_type=True))
    assert error is not None and "differs from this agent's own model (field q0)" in error
    body["qp"]["a_eq"]["row"] = b"\xff\xff\xff\xff" * 3
    with pytest.raises(ValueError, match="qp"):
        parse_payload(msgpack.packb(body, use_bin_type=True))


def test_agent_refuses_a_configuration_announced_too_large():
    agent = joined_agent()
    acts = agent.on_message(0.0, ConfigChunk(config_id=9, index=0, count=10**6, data=b"x"))
    assert acts == [] and agent.counters["bad_chunk"] == 1
    big = ConfigChunk(config_id=10, index=0, count=4000, data=bytes(2000))
    for i in range(2100):
        agent.on_message(0.0, ConfigChunk(config_id=10, index=i, count=4000, data=big.data))
    assert agent.counters["bad_chunk"] > 1  # over 4 MiB: the rest is refused, nothing is kept
