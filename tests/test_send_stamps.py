"""Every send is stamped at the send, and the clock source says what the dD/dU split is worth.

The sans-IO machines hand out ``Send`` actions whose ``stamp`` the driver calls with its clock right before
it encodes the datagram: the coordinator's t1 per area (a Broadcast, a ClockProbe) and the agent's t3 (a
LocalUpdate, a ClockReply) are those stamps, not the time the machine made the message. Driven by hand here
(no driver, no clock); the drivers' side is tests/test_live_clock.py and the simulator run below.
"""

from __future__ import annotations

import collections
import csv
import itertools
from pathlib import Path

import numpy as np
import pytest

from extods.admm.consensus import ConsensusState
from extods.case.config import load_config
from extods.case.prepared import prepare_case
from extods.clock import OffsetEstimator, one_way_split
from extods.impairment import Impairment
from extods.policy import make_policy
from extods.protocol.agent import AgentMachine
from extods.protocol.clock_probes import ClockProbes
from extods.protocol.events import Send, StartSolve, outgoing
from extods.protocol.iteration_window import IterationWindow
from extods.protocol.recorder import RunRecorder
from extods.protocol.settings import CoordinatorSettings
from extods.protocol.verify import Verifier
from extods.sim.runner import Simulation
from extods.wire.messages import Broadcast, ClockProbe, ClockReply, LocalUpdate

DEFAULT = Path(__file__).resolve().parents[1] / "configs" / "ieee123_5area.toml"

INDEX = {1: np.array([0, 1]), 2: np.array([0, 1])}
TAU0 = np.array([1.0, 0.5])
WALL_S = 1000.0  # wall minus monotonic of the coordinator's driver


def make_window(*, clock_source: str = "estimated") -> IterationWindow:
    areas = tuple(INDEX)
    settings = CoordinatorSettings(epsilon=1e-9, max_iter=50, clock_source=clock_source)
    wall = lambda now: now + WALL_S  # noqa: E731
    clock = ClockProbes(areas, settings, configured=lambda a: True, wall=wall)
    return IterationWindow(
        {1: (), 2: ()}, consensus=ConsensusState.start(INDEX, 50.0, TAU0),
        policy=make_policy("static", threshold_s=5.0), verifier=Verifier(), settings=settings, rebroadcasting=False,
        clock=clock, recorder=RunRecorder(areas), counters=collections.Counter(), wall=wall,
        perf_counter=(1e-4 * k for k in itertools.count()).__next__,
        on_end=lambda now, reason, message: [],
    )


def sends(actions: list) -> dict[int, Send]:
    return {a.to: a for a in actions if isinstance(a, Send) and isinstance(a.message, Broadcast)}


def update(b: Broadcast, *, t2: float, t3: float) -> LocalUpdate:
    return LocalUpdate(iteration=b.iteration, gamma=np.asarray(b.tau) + 1e-3, t2=t2, t3=t3, t_lo_s=0.004,
                       status="Solved", objective=0.1)


def test_each_area_s_t1_is_its_own_send_not_the_iteration_s_start():
    w = make_window()
    out = sends(w.start(0.0))
    assert all(s.stamp is not None for s in out.values())
    # the driver sends area 1's broadcast 1 ms after the machine made it, area 2's 9 ms after (a loaded host)
    b1, b2 = outgoing(out[1], 0.001), outgoing(out[2], 0.009)
    assert (b1.t1, b2.t1) == (WALL_S + 0.001, WALL_S + 0.009)
    np.testing.assert_array_equal(b2.tau, out[2].message.tau)
    # each arrives 20 ms after its own send; the agents hold it 5 ms; each answer takes 20 ms back
    w.on_update(0.046, 1, update(b1, t2=b1.t1 + 0.020, t3=b1.t1 + 0.025))
    w.on_update(0.054, 2, update(b2, t2=b2.t1 + 0.020, t3=b2.t1 + 0.025))
    _, rows = w.recorder.drain()
    rtt = {r.area: r.rtt_s for r in rows}
    assert rtt[1] == pytest.approx(0.040, abs=1e-9) and rtt[2] == pytest.approx(0.040, abs=1e-9)
    # with the round's start as t1, area 2 would have shown 49 ms


def test_a_rebroadcast_resends_the_stamped_copy():
    w = make_window()
    w.rebroadcasting = True
    out = sends(w.start(0.0))
    sent = outgoing(out[1], 0.002)
    again = sends(w.on_timer(w.settings.rebroadcast_initial_s + 0.01))
    assert again[1].stamp is None and again[1].message.t1 == sent.t1


def test_the_agent_s_t3_is_its_send_and_a_repeat_carries_the_same_update():
    agent = AgentMachine(1, nonce=bytes(16), wall_minus_mono_s=50.0)
    agent.state = "ready"  # configured (the handshake and the configuration are tests/test_protocol.py's)
    b = Broadcast(iteration=0, tau=TAU0, lam=np.zeros(2), t1=0.0)
    assert isinstance(agent.on_message(1.0, b)[0], StartSolve)
    done = agent.solve_finished(1.004, gamma=TAU0, objective=0.1, status="Solved", t_lo_s=0.004)
    send = next(a for a in done if isinstance(a, Send))
    assert send.stamp is not None and send.message.t3 == 51.004  # what a driver that never sends would have
    sent = outgoing(send, 1.0065)  # the driver encodes it 2.5 ms later (e.g. after another area's work)
    assert (sent.t2, sent.t3) == (51.0, 51.0065)
    repeat = agent.on_message(1.2, b)  # the coordinator asks again: the same update, the same stamps
    assert [a.message for a in repeat if isinstance(a, Send)] == [sent]


def test_clock_probes_and_replies_are_stamped_at_their_sends():
    settings = CoordinatorSettings()
    probes = ClockProbes((1,), settings, configured=lambda a: True, wall=lambda now: now + WALL_S)
    probes.arm(0.0, 1)
    (probe,) = probes.probe(0.0)
    assert outgoing(probe, 0.003) == ClockProbe(t1=WALL_S + 0.003)
    agent = AgentMachine(1, nonce=bytes(16), wall_minus_mono_s=7.0)
    agent.state = "ready"
    (reply,) = agent.on_message(2.0, ClockProbe(t1=WALL_S + 0.003))
    assert outgoing(reply, 2.001) == ClockReply(t1=WALL_S + 0.003, t2=9.0, t3=9.001)


def test_system_clocks_split_one_way_and_the_estimate_only_up_to_the_asymmetry():
    # 5 ms down, 30 ms up, clocks that agree: the estimate sees an offset of (5 - 30) / 2 = -12.5 ms
    stamps = (100.0, 100.005, 100.006, 100.036)
    est = OffsetEstimator()
    est.add(*stamps)
    assert est.offset_s == pytest.approx(-0.0125) and est.bound_s == pytest.approx(0.0175)
    dd, du = est.split(*stamps)
    assert dd == pytest.approx(0.0175) and du == pytest.approx(0.0175)  # wrong, by less than the bound
    assert abs(dd - 0.005) <= est.bound_s + 1e-12
    assert one_way_split(*stamps) == pytest.approx((0.005, 0.030))
    for source, want in (("estimated", (0.0175, 0.0175)), ("system", (0.005, 0.030))):
        w = make_window(clock_source=source)
        out = sends(w.start(0.0))
        b = outgoing(out[1], 0.0)
        w.on_update(0.036, 1, update(b, t2=b.t1 + 0.005, t3=b.t1 + 0.006))
        (row,) = w.recorder.drain()[1]
        assert (row.dd_s, row.du_s) == pytest.approx(want), source
        assert row.rtt_s == pytest.approx(0.035)


def test_an_unknown_clock_source_is_refused():
    with pytest.raises(ValueError, match="clock source 'gps'"):
        ClockProbes((1,), CoordinatorSettings(clock_source="gps"), configured=lambda a: True, wall=lambda n: n)


def test_the_dynamic_policy_sees_the_same_delays_whatever_the_clocks_and_their_source(tmp_path: Path):
    """RTT and Tlo need no clock: the paper's dynamic rule picks the same thresholds with agent clocks seconds
    off and with either clock source; only the split moves, and trusting wrong clocks shows in the summary."""
    cfg = load_config(DEFAULT)
    cfg.partition.areas = 3
    cfg.admm.max_iter = 16
    case = prepare_case(cfg)
    links = {"downlink": {"dist": "uniform", "low_s": 0.004, "high_s": 0.008},
             "uplink": {"dist": "uniform", "low_s": 0.025, "high_s": 0.035},
             "compute": {"dist": "uniform", "low_s": 0.01, "high_s": 0.03}}
    true_clocks = Impairment.from_dict({"defaults": links})
    wrong_clocks = Impairment.from_dict({"defaults": links, "areas": {"2": {"clock_offset_s": 3.0},
                                                                     "3": {"clock_offset_s": -0.2}}})
    runs = {}
    for name, source, imp in (("true", "estimated", true_clocks), ("estimated", "estimated", wrong_clocks),
                              ("system", "system", wrong_clocks)):
        case.config.clock.source = source
        sim = Simulation(case, make_policy("dynamic", thr0_s=0.2, batch=4), imp, seed=3, compute="modelled",
                         tcc_s=0.001)
        summary = sim.run(tmp_path / name)
        with open(tmp_path / name / "iterations.csv", newline="", encoding="utf-8") as f:
            runs[name] = (summary, [float(r["threshold_s"]) for r in csv.DictReader(f)])
    thresholds = runs["true"][1]
    assert len(set(thresholds)) > 2  # the rule did adapt
    for name in ("estimated", "system"):
        assert runs[name][1] == pytest.approx(thresholds, abs=1e-9), name
    system = {a["area"]: a for a in runs["system"][0]["areas"]}
    assert runs["system"][0]["clock_source"] == "system" and system[2]["dd_du_measured"]
    assert system[2]["dd_mean_s"] == pytest.approx(3.006, abs=0.002)  # the clock's 3 s, trusted, is in dD
    assert system[2]["clock_offset_at_least_s"] > 2.9  # ... and the summary says the clocks disagree
    assert system[1]["dd_mean_s"] == pytest.approx(0.006, abs=0.002) and system[1]["clock_offset_at_least_s"] == 0.0
    estimated = {a["area"]: a for a in runs["estimated"][0]["areas"]}
    assert not estimated[2]["dd_du_measured"] and estimated[2]["dd_mean_s"] is None
    # the estimate finds the 3 s, up to half the path asymmetry, and says how far off it may be
    assert abs(estimated[2]["clock_offset_s"] - 3.0) <= estimated[2]["clock_offset_bound_s"]
    assert estimated[2]["dd_du_error_bound_s"] == estimated[2]["clock_offset_bound_s"] > 0.01
