"""The iteration window on its own: a solve, then a second solve in the same session (``start`` again)."""

from __future__ import annotations

import collections
import itertools

import numpy as np
import pytest

from extods.admm.consensus import ConsensusState
from extods.policy import make_policy
from extods.protocol.clock_probes import ClockProbes
from extods.protocol.events import Send
from extods.protocol.iteration_window import IterationWindow
from extods.protocol.recorder import RunRecorder
from extods.protocol.settings import CoordinatorSettings
from extods.protocol.verify import Verifier
from extods.wire.messages import Broadcast, LocalUpdate

INDEX = {1: np.array([0, 1]), 2: np.array([0, 1])}
TAU0 = np.array([1.0, 0.5])


def make_window(ends: list, *, max_iter: int) -> IterationWindow:
    areas = tuple(INDEX)
    settings = CoordinatorSettings(epsilon=1e-6, max_iter=max_iter)
    clock = ClockProbes(areas, settings, configured=lambda a: True, wall=lambda now: now)
    return IterationWindow(
        {1: (("pv1", "a"),), 2: ()}, consensus=ConsensusState.start(INDEX, 50.0, TAU0),
        policy=make_policy("static", threshold_s=0.2), verifier=Verifier(), settings=settings, rebroadcasting=False,
        clock=clock, recorder=RunRecorder(areas), counters=collections.Counter(), wall=lambda now: now,
        perf_counter=(1e-4 * k for k in itertools.count()).__next__,
        on_end=lambda now, reason, message: ends.append((now, reason)) or [],
    )


def broadcasts(actions) -> dict[int, Broadcast]:
    return {a.to: a.message for a in actions if isinstance(a, Send) and isinstance(a.message, Broadcast)}


def answer(w: IterationWindow, b: Broadcast, area: int, at: float, *, offset: float = 1e-3) -> list:
    gamma = np.asarray(b.tau) + offset
    pv = np.array([1.0, 2.0]) if area == 1 else np.zeros(0)
    msg = LocalUpdate(iteration=b.iteration, gamma=gamma, t2=b.t1 + 0.005, t3=b.t1 + 0.015, t_lo_s=0.01,
                      status="Solved", objective=0.1, pv=pv)
    return w.on_update(at, area, msg)


def test_a_second_solve_continues_the_session_and_every_area_iteration_keeps_one_outcome():
    ends: list = []
    w = make_window(ends, max_iter=2)
    b = broadcasts(w.start(0.0))
    assert sorted(b) == [1, 2] and b[1].iteration == 0 and (w.solve, w.iterations) == (0, 1)
    answer(w, b[1], 1, 0.02)
    b = broadcasts(answer(w, b[2], 2, 0.03))  # both in: iteration 1 begins
    assert b[1].iteration == 1
    answer(w, b[1], 1, 0.05)
    assert w.on_timer(0.03 + 0.2) == [] and ends == [(0.23, "max_iter")]  # area 2 silent; max_iter ends solve 0
    assert not w.open
    old = b[2]
    tau_carried = w.consensus.local_view(1)[0].copy()
    b = broadcasts(w.start(1.0, k0=w.k + 1))  # warm start: the consensus state as solve 0 left it
    assert (w.solve, w.k, w.iterations) == (1, 2, 1)
    np.testing.assert_array_equal(b[1].tau, tau_carried)
    assert answer(w, old, 2, 1.01) == [] and w.counters["unknown_iteration"] == 1  # solve 0's straggler
    answer(w, b[1], 1, 1.02)
    answer(w, b[2], 2, 1.03)
    its, ars = w.recorder.drain()
    assert [r.k for r in its] == [0, 1, 2]
    outcomes = sorted((r.k, r.area, r.outcome) for r in ars)
    assert outcomes == [(0, 1, "on_time"), (0, 2, "on_time"), (1, 1, "on_time"), (1, 2, "lost"),
                        (2, 1, "on_time"), (2, 2, "on_time")]
    assert w.recorder.tallies[2].lost == 1 and w.recorder.on_time_counts() == {1: 3, 2: 2}


def test_a_solve_cannot_start_while_one_runs():
    w = make_window([], max_iter=5)
    w.start(0.0)
    with pytest.raises(RuntimeError, match="solve 0 is still running"):
        w.start(0.1)
