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


def _wait_all_window(n_areas: int) -> IterationWindow:
    """A wait-all window with re-broadcasts over ``n_areas`` areas in a chain (neighbours share one entry)."""
    index = {a: np.array([i for i in (a - 2, a - 1) if 0 <= i < n_areas - 1]) for a in range(1, n_areas + 1)}
    areas = tuple(index)
    settings = CoordinatorSettings(epsilon=1e-6, max_iter=100)
    clock = ClockProbes(areas, settings, configured=lambda a: True, wall=lambda now: now)
    return IterationWindow(
        {a: () for a in areas}, consensus=ConsensusState.start(index, 50.0, np.ones(n_areas - 1)),
        policy=make_policy("wait-all"), verifier=Verifier(), settings=settings, rebroadcasting=True,
        clock=clock, recorder=RunRecorder(areas), counters=collections.Counter(), wall=lambda now: now,
        perf_counter=(1e-4 * k for k in itertools.count()).__next__, on_end=lambda now, reason, message: [],
    )


def _deadline_work(n_areas: int, iterations: int = 3) -> int:
    """Lines executed in next_deadline while every area answers, one after the other, with the driver asking
    for the next deadline after each answer; every answer is checked against the brute-force minimum."""
    import sys

    w = _wait_all_window(n_areas)
    lines = 0

    def local(frame, event, arg):
        nonlocal lines
        if event == "line":
            lines += 1
        return local

    def tracer(frame, event, arg):
        code = frame.f_code
        if code.co_name == "next_deadline" or (frame.f_back is not None
                                               and frame.f_back.f_code.co_name == "next_deadline"):
            return local
        return None

    b = broadcasts(w.start(0.0))
    now = 0.0
    for _ in range(iterations):
        order = sorted(b)
        for i, a in enumerate(order):
            now += 1e-3
            if i == 1:  # the waiting areas are overdue: their re-broadcasts fire, their times move on
                first = min(w._rebroadcast_at[x] for x in w._waiting)
                assert w.next_deadline() == first
                due = sorted(x for x in w._waiting if w._rebroadcast_at[x] <= first)
                assert [s.to for s in w.on_timer(first)] == due
                assert w.next_deadline() > first
                now = first
            actions = answer(w, b[a], a, now)
            if i < len(order) - 1:
                expected = min([w._deadline, *(w._rebroadcast_at[x] for x in w._waiting if x in w._rebroadcast_at)])
                sys.settrace(tracer)
                try:
                    got = w.next_deadline()
                finally:
                    sys.settrace(None)
                assert got == expected
        b = broadcasts(actions)
    return lines


def test_next_deadline_work_grows_linearly_with_the_areas():
    """Work count, not time: over an iteration the driver asks for the next deadline after every update, so
    a pass over the waiting areas per call made the iteration O(areas^2); the lazy heap keeps it O(areas)
    (amortised, up to a log factor)."""
    small, large = _deadline_work(10), _deadline_work(80)
    assert large <= 1.5 * 8 * small, (small, large)
