"""The coordinator verifies, not trusts; and the protocol details of one outcome per (area, k), validated
thresholds, the re-broadcast setting and the retransmitted flag. Sans-IO, driven by hand with a fake clock.
"""

from __future__ import annotations

import dataclasses

import msgpack
import numpy as np
import pytest

from extods.admm.consensus import ConsensusState
from extods.policy import StaticThreshold, ThresholdPolicy, make_policy
from extods.protocol.coordinator import CoordinatorMachine, CoordinatorSettings
from extods.protocol.verify import (
    AreaAudit,
    AreaLimits,
    Recomputation,
    Verifier,
    VerifySettings,
    check_update,
    gamma_tolerance,
    own_setpoints,
)
from extods.wire.messages import Broadcast, FinalSetpoints, LocalUpdate
from test_protocol import INDEX, TAU0, Driver, sends

# area 1: two shared entries and one PV phase (p = 1 kW, q = 2 kvar in Driver.reply); area 2: no PV
LIMITS = {
    1: AreaLimits(shared_lo=np.array([0.8, -1.0]), shared_hi=np.array([1.2, 1.0]), objective_max=1.0,
                  pv_p_max_kw=np.array([5.0]), pv_s_max_kva=np.array([5.0])),
    2: AreaLimits(shared_lo=np.array([0.8, -1.0]), shared_hi=np.array([1.2, 1.0]), objective_max=1.0,
                  pv_p_max_kw=np.zeros(0), pv_s_max_kva=np.zeros(0)),
}


def start(policy, *, verifier=None, settings=None) -> Driver:
    d = Driver(policy, settings=settings)
    d.machine.verifier = verifier if verifier is not None else Verifier(limits=LIMITS)
    d.collect_broadcasts(d.register())
    return d


def update(d: Driver, area: int, *, at: float, **change):
    """Area's update for its newest broadcast (as Driver.reply) with fields changed, arriving at ``at``."""
    b = d.broadcasts[area]
    t2 = b.t1 + 0.005
    msg = LocalUpdate(iteration=b.iteration, gamma=np.asarray(b.tau) + 1e-3, t2=t2, t3=t2 + 0.02, t_lo_s=0.02,
                      status="Solved", objective=0.1, pv=np.array([1.0, 2.0]) if area == 1 else np.zeros(0))
    msg = dataclasses.replace(msg, **change)
    d.now = at
    acts = d.machine.on_message(at, area, msg)
    d.collect_broadcasts(acts)
    return acts


GOOD = LocalUpdate(iteration=0, gamma=np.array([1.0, 0.5]), t2=1.0, t3=1.02, t_lo_s=0.02, status="Solved",
                   objective=0.1, pv=np.array([3.0, 4.0]))


@pytest.mark.parametrize(
    ("change", "says"),
    [
        ({"gamma": np.array([1.0, 0.5, 0.0])}, "shape"),
        ({"gamma": np.array([np.nan, 0.5])}, "not finite"),
        ({"gamma": np.array([1e300, 0.5])}, "outside its bounds"),
        ({"gamma": np.array([1.0, -1.5])}, "gamma[1]"),
        ({"objective": -0.5}, "objective"),
        ({"objective": 1.5}, "outside [0, 1]"),
        ({"objective": float("inf")}, "not finite"),
        ({"pv": np.array([1e9, 0.0])}, "p = 1e+09 kW outside [0, 5]"),
        ({"pv": np.array([-1.0, 0.0])}, "outside [0, 5]"),
        ({"pv": np.array([4.0, 4.0])}, "above its rating 5 kVA"),
        ({"pv": np.array([1.0])}, "pv has 1 values, expected 2"),
        ({"t_lo_s": float("nan")}, "timing"),
        ({"t3": float("inf")}, "timing"),
    ],
)
def test_check_update_names_what_is_implausible(change, says):
    assert check_update(GOOD, n_shared=2, n_pv=1, limits=LIMITS[1]) is None
    why = check_update(dataclasses.replace(GOOD, **change), n_shared=2, n_pv=1, limits=LIMITS[1])
    assert why is not None and says in why


def test_pv_within_solver_tolerance_of_its_capability_is_plausible():
    p_edge = dataclasses.replace(GOOD, pv=np.array([5.0 + 5e-4, 0.0]))  # 0.5 W over: solver tolerance
    assert check_update(p_edge, n_shared=2, n_pv=1, limits=LIMITS[1]) is None
    s_edge = dataclasses.replace(GOOD, pv=np.array([3.0, 4.0 + 5e-4]))
    assert check_update(s_edge, n_shared=2, n_pv=1, limits=LIMITS[1]) is None


def test_implausible_update_is_dropped_counted_and_treated_as_late():
    # epsilon 1.0: any iteration where every area's update is used would converge at once
    d = start(make_policy("static", threshold_s=0.5), settings=CoordinatorSettings(epsilon=1.0, max_iter=50))
    t0 = d.now
    held = d.machine.consensus.gammas[1].copy()
    update(d, 1, at=t0 + 0.02, gamma=np.array([1e300, 0.5]))
    assert d.machine.k == 0, "area 2 is still to come"
    update(d, 2, at=t0 + 0.03)
    m = d.machine
    assert m.k == 1, "the window closed once both had answered: no wait for a dropped update"
    assert m.phase == "iterating", "no convergence in an iteration without area 1's update"
    np.testing.assert_array_equal(m.consensus.gammas[1], held)  # its previous gamma stood in
    s1 = m.statistics().area(1)
    assert (s1.implausible, s1.on_time, s1.late) == (1, 0, 0)
    assert m.counters["implausible_update"] == 1
    _, ars = m.drain_records()
    assert [(a.area, a.k, a.outcome) for a in ars] == [(1, 0, "implausible"), (2, 0, "on_time")]
    # its timing was plausible, so it is still measured
    assert ars[0].rtt_s == pytest.approx(0.0)


def test_an_area_that_stays_implausible_ends_the_run_naming_it():
    verifier = Verifier(limits=LIMITS, settings=VerifySettings(implausible_limit=3))
    d = start(make_policy("static", threshold_s=0.5), verifier=verifier)
    for k in range(3):
        assert d.machine.k == k and d.machine.phase == "iterating"
        t0 = d.now
        update(d, 2, at=t0 + 0.01)
        pv = np.array([1.0, 2.0]) if k == 1 else np.array([1e9, 0.0])  # k = 1 plausible: the count starts again
        acts = update(d, 1, at=t0 + 0.02, pv=pv)
    assert d.machine.phase == "iterating" and d.machine.window.areas[1].implausible_run == 1
    for _ in range(2):
        t0 = d.now
        update(d, 2, at=t0 + 0.01)
        acts = update(d, 1, at=t0 + 0.02, pv=np.array([1e9, 0.0]))
    m = d.machine
    assert m.outcome.status == "implausible"
    assert "area 1 sent 3 implausible updates in a row" in m.outcome.message and "1e+09 kW" in m.outcome.message
    finals = sends(acts, FinalSetpoints)
    assert finals and not any(f.message.converged for f in finals)
    # setpoints come only from used updates: area 1's only used one had p = 1 kW
    assert m.setpoints_of(1) == (("pv1", "a", 1.0, 2.0),)


class _Audit:
    """A stand-in for the coordinator's own model: the areas' problems give ``own_gamma`` (default: reported)."""

    def __init__(self, machine: CoordinatorMachine, own_gamma=None, own_objective=None, own_pv=None) -> None:
        self.machine = machine
        self.own_gamma = own_gamma or {}
        self.own_objective = own_objective or {}
        self.own_pv = own_pv or {}
        self.calls: list[tuple[dict, dict]] = []

    def __call__(self, setpoints, inputs) -> Recomputation:
        self.calls.append((dict(setpoints), dict(inputs)))
        m = self.machine
        audit = {a: AreaAudit(self.own_gamma.get(a, m.consensus.gammas[a]), self.own_objective.get(a, 0.1),
                              self.own_pv.get(a, np.asarray(setpoints[a])), "Solved") for a in m.area_ids}
        return Recomputation({1: 0.06, 2: 0.05}, np.array([1.0, 0.5]), 0.97, 1.02, audit,
                             own_setpoints(setpoints, audit))


def _converge(d: Driver):
    t0 = d.now
    update(d, 1, at=t0 + 0.01)
    return update(d, 2, at=t0 + 0.02)  # epsilon 1.0: converged at once


def test_final_audit_agreeing_gives_converged_and_the_recomputed_objective():
    d = start(make_policy("static", threshold_s=0.2), settings=CoordinatorSettings(epsilon=1.0, max_iter=5))
    # within the slack another solver needs: setpoints 0.1 kW off (tolerance 0.01 + 2 % of 5 kVA)
    audit = _Audit(d.machine, own_pv={1: np.array([1.1, 2.0])})
    d.machine.verifier = Verifier(limits=LIMITS, recompute=audit)
    b1 = d.broadcasts[1]
    acts = _converge(d)
    m = d.machine
    assert m.outcome.status == "converged" and all(f.message.converged for f in sends(acts, FinalSetpoints))
    (setpoints, inputs), = audit.calls
    np.testing.assert_array_equal(setpoints[1], [1.0, 2.0])
    # what is sent and written is the coordinator's own solve (p = 1.1 kW), not the agent's report (1.0)
    final = next(f.message for f in sends(acts, FinalSetpoints) if f.to == 1)
    assert final.setpoints == (("pv1", "a", 1.1, 2.0),) == m.setpoints_of(1)
    assert m.statistics().area(1).setpoints == (("pv1", "a", 1.1, 2.0),)
    assert inputs[1] is b1  # the broadcast the used update answered
    r = m.final_report
    assert r.agrees and r.objective == pytest.approx(0.11) and (r.v_min_pu, r.v_max_pu) == (0.97, 1.02)
    from extods.results.summary import build_summary

    summary = build_summary(mode="sim", stats=m.statistics(), total_time_s=0.0, t_cc_s=[], area_sizes={},
                            centralized_objective=None)
    assert summary["objective"] == pytest.approx(0.11) and summary["objective_source"] == "recomputed"
    assert summary["agents_objective"] == pytest.approx(0.2)
    assert summary["v_min_pu"] == 0.97 and summary["final_check"]["agrees"]
    assert [a["implausible"] for a in summary["areas"]] == [0, 0]


@pytest.mark.parametrize("lie", ["gamma", "objective", "setpoints"])
def test_final_audit_disagreeing_names_the_area_and_is_not_converged(lie):
    d = start(make_policy("static", threshold_s=0.2), settings=CoordinatorSettings(epsilon=1.0, max_iter=5))
    m = d.machine
    liar = 1 if lie == "setpoints" else 2
    if lie == "gamma":  # area 2's own solve differs from what it reported by 0.01 (a biased gamma)
        audit = _Audit(m, own_gamma={2: np.asarray(d.broadcasts[2].tau) + 1e-3 - 0.01})
    elif lie == "objective":  # area 2 reported 0.1, its problem gives 0.1 - 1 (an objective lie of +1)
        audit = _Audit(m, own_objective={2: 0.1 - 1.0})
    else:  # area 1 reported p = 1 kW of its 5 kVA unit, its problem gives 2 kW (tolerance 0.01 + 2 % of 5)
        audit = _Audit(m, own_pv={1: np.array([2.0, 2.0])})
    m.verifier = Verifier(limits=LIMITS, recompute=audit)
    acts = _converge(d)
    assert m.outcome.status == "inconsistent"
    assert f"area {liar}:" in m.outcome.message and f"area {3 - liar}:" not in m.outcome.message
    assert m.final_report.disagreeing == (liar,)
    assert not any(f.message.converged for f in sends(acts, FinalSetpoints))


class _Recording(StaticThreshold):
    """A static policy that remembers what it was told."""

    def __init__(self, threshold_s: float) -> None:
        super().__init__(threshold_s)
        self.observed: list[tuple[int, int, bool]] = []
        self.lost: list[tuple[int, int]] = []

    def observe(self, sample) -> None:
        self.observed.append((sample.area, sample.iteration, sample.on_time))

    def observe_lost(self, area: int, k: int) -> None:
        self.lost.append((area, k))


def test_an_update_overtaken_and_counted_lost_gets_no_second_outcome():
    policy = _Recording(0.1)
    d = start(policy)
    t0 = d.now
    b0 = d.broadcasts[2]
    update(d, 1, at=t0 + 0.02)
    d.timer(t0 + 0.1)  # area 2 silent in iteration 0
    t1 = d.now
    update(d, 1, at=t1 + 0.02)
    update(d, 2, at=t1 + 0.05)  # area 2 answers iteration 1: iteration 0 is counted lost
    # ... and then iteration 0's update, held up in the network, arrives after all
    d.broadcasts[2] = b0
    assert update(d, 2, at=t1 + 0.06) == []
    m = d.machine
    _, ars = m.drain_records()
    rows = [(a.k, a.outcome) for a in ars if a.area == 2]
    assert rows == [(0, "lost"), (1, "on_time")]  # exactly one row per (area, k)
    s2 = m.statistics().area(2)
    assert (s2.lost, s2.late, s2.on_time) == (1, 0, 1)
    assert m.counters["arrived_after_lost"] == 1
    assert policy.lost == [(2, 0)] and (2, 0, False) not in policy.observed  # the policy is told once


class _Returns(ThresholdPolicy):
    name = "returns"

    def __init__(self, values) -> None:
        self.values = list(values)

    def threshold_s(self, k: int) -> float:
        return self.values[min(k, len(self.values) - 1)]


@pytest.mark.parametrize("bad", [float("nan"), 0.0, -0.1, float("inf"), "0.2", None])
def test_a_policy_returning_a_bad_threshold_ends_the_run_with_a_clear_message(bad):
    d = start(_Returns([0.2, bad]))
    t0 = d.now
    update(d, 1, at=t0 + 0.01)
    acts = update(d, 2, at=t0 + 0.02)  # iteration 0 done: iteration 1 asks for its threshold
    m = d.machine
    assert m.outcome.status == "policy_error" and m.outcome.iterations == 1
    assert f"returned threshold {bad!r} s for iteration 1" in m.outcome.message
    assert "finite" in m.outcome.message and "> 0" in m.outcome.message
    assert not sends(acts, Broadcast) and sends(acts, FinalSetpoints)


def test_a_bad_threshold_before_the_first_iteration_is_caught_as_well():
    d = Driver(_Returns([float("nan")]))
    with pytest.raises(AssertionError):  # the Driver expects iterations to begin
        d.register()
    assert d.machine.outcome.status == "policy_error" and d.machine.outcome.iterations == 0


@pytest.mark.parametrize("threshold", ["nan", "0", "-1", "inf"])
def test_bad_thresholds_on_the_command_line_are_usage_errors(threshold, capsys, tmp_path):
    from extods.cli.main import main
    from test_sim import DEFAULT

    assert main(["sim", "--config", str(DEFAULT), "--threshold", threshold, "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "--threshold: " in err and "threshold_s must be" in err and len(err.strip().splitlines()) == 1
    # the same value in a config file's [policy] (TOML has nan and inf) names the file
    text = DEFAULT.read_text(encoding="utf-8")
    text = text.replace('name = "wait-all"', f'name = "static"\nthreshold_s = {threshold}')
    text = text.replace('"../feeders/', f'"{DEFAULT.parent.parent / "feeders"}/')
    config = tmp_path / "case.toml"
    config.write_text(text, encoding="utf-8")
    assert main(["sim", "--config", str(config), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert f"{config}: [policy]: " in err and "threshold_s must be" in err and len(err.strip().splitlines()) == 1


def _rebroadcast_times(policy, mode: str) -> list[float]:
    d = start(policy, settings=CoordinatorSettings(epsilon=1e-9, max_iter=50, rebroadcast=mode))
    t0 = d.now
    update(d, 1, at=t0 + 0.01)
    times = []
    while d.machine.k == 0:
        at = d.machine.next_deadline()
        acts = d.timer(at)
        if any(s.to == 2 and s.message.iteration == 0 for s in sends(acts, Broadcast)):
            times.append(round(at - t0, 6))
    return times


def test_rebroadcast_setting_decides_who_resends_an_overdue_broadcast():
    static = lambda: make_policy("static", threshold_s=5.0)  # noqa: E731 - longer than the 1 s first timeout
    assert _rebroadcast_times(static(), "wait-all") == []  # the default: the paper's static experiment as is
    assert _rebroadcast_times(static(), "always") == [1.0, 3.0]
    assert _rebroadcast_times(make_policy("wait-all"), "wait-all") == [1.0, 3.0, 7.0, 15.0]
    assert _rebroadcast_times(make_policy("wait-all"), "never") == []


def test_summary_reports_the_rebroadcast_setting_and_whether_it_applied():
    from extods.results.summary import build_summary

    for policy, mode, applied in ((make_policy("static", threshold_s=0.2), "wait-all", False),
                                  (make_policy("static", threshold_s=0.2), "always", True),
                                  (make_policy("wait-all"), "never", False)):
        d = start(policy, settings=CoordinatorSettings(rebroadcast=mode))
        summary = build_summary(mode="sim", stats=d.machine.statistics(), total_time_s=0.0, t_cc_s=[], area_sizes={},
                                centralized_objective=None)
        assert (summary["rebroadcast"], summary["rebroadcasting"]) == (mode, applied)


def test_unknown_rebroadcast_mode_is_refused():
    with pytest.raises(ValueError, match="rebroadcast 'sometimes'"):
        CoordinatorMachine(payloads={}, pv_phases={}, consensus=ConsensusState.start(INDEX, 50.0, TAU0),
                           policy=make_policy("wait-all"), settings=CoordinatorSettings(rebroadcast="sometimes"),
                           perf_counter=lambda: 0.0)


def test_rows_of_retransmitted_iterations_are_flagged(tmp_path):
    from extods.results.writer import TraceWriter
    from test_sim import read_csv

    d = start(make_policy("wait-all"))
    t0 = d.now
    update(d, 1, at=t0 + 0.05)
    d.timer(t0 + 1.0)  # area 2's update is overdue: the broadcast goes again
    update(d, 2, at=t0 + 1.02)
    its, ars = d.machine.drain_records()
    assert [(a.area, a.retransmitted) for a in ars] == [(1, False), (2, True)]
    with TraceWriter(tmp_path) as w:
        w.write(its, ars)
    rows = read_csv(tmp_path / "area_iterations.csv")
    assert [(r["area"], r["retransmitted"]) for r in rows] == [("1", "0"), ("2", "1")]
    assert list(rows[0])[8:10] == ["outcome", "retransmitted"]  # then the columns added later


# -- the PV order, pinned in the configuration ---------------------------------------------------
@pytest.fixture(scope="module")
def case():
    from extods.case.config import load_config
    from extods.case.prepared import prepare_case
    from test_sim import DEFAULT

    return prepare_case(load_config(DEFAULT))


def test_pv_order_is_pinned_in_the_payload_and_checked_by_name(case):
    from extods.area.payload import parse_payload
    from extods.area.worker import AreaWorker

    area = max(case.pv_phases, key=lambda a: len(case.pv_phases[a]))
    config = parse_payload(case.payloads[area])
    assert config.payload.pv_phases == case.pv_phases[area] and len(config.payload.pv_phases) > 1
    worker = AreaWorker()
    assert worker.build(case.payloads[area]) is None
    assert [(ph.pv, ph.phase) for ph in worker.problem.model.pv_phases] == list(case.pv_phases[area])
    # the same count in another order (what a length comparison would let through) is refused
    body = msgpack.unpackb(case.payloads[area], raw=False)
    body["pv_phases"] = body["pv_phases"][::-1]
    error = AreaWorker().build(msgpack.packb(body, use_bin_type=True))
    assert error is not None and "pins the PV phases" in error and len(error.splitlines()) == 1


def test_case_bounds_hold_a_clean_run_and_not_the_insider_values(case):
    from extods.case.bounds import build_verifier
    from extods.sim.runner import Simulation

    verifier = build_verifier(case)
    sim = Simulation(case, make_policy("wait-all"))
    seen: dict[int, list[LocalUpdate]] = {a: [] for a in case.index}
    on_message = sim.coordinator.on_message

    def spy(now, sender, message):
        if isinstance(message, LocalUpdate):
            seen[sender].append(message)
        return on_message(now, sender, message)

    sim.coordinator.on_message = spy  # type: ignore[method-assign]
    summary = sim.run()
    assert summary["converged"] and all(a["implausible"] == 0 for a in summary["areas"])
    assert summary["rebroadcast"] == "wait-all" and summary["rebroadcasting"] is True
    assert summary["final_check"]["agrees"] and summary["objective_source"] == "recomputed"
    assert summary["v_min_pu"] >= 0.95 - 1e-6 and summary["v_max_pu"] <= 1.05 + 1e-6
    # the recomputed power flow and the agents' sum differ only by ADMM's accuracy
    assert summary["objective"] == pytest.approx(summary["agents_objective"], rel=2e-3)
    for a, updates in seen.items():
        lim = verifier.limits[a]
        n_pv = len(case.pv_phases[a])
        assert all(check_update(u, n_shared=len(case.index[a]), n_pv=n_pv, limits=lim) is None for u in updates)
        last = updates[-1]
        if a != 1:  # downstream areas own their root voltage: 1 pu^2 off it is physically absurd
            assert check_update(dataclasses.replace(last, gamma=last.gamma + 1.0), n_shared=len(case.index[a]),
                                n_pv=n_pv, limits=lim) is not None
        assert check_update(dataclasses.replace(last, gamma=last.gamma + 1e300), n_shared=len(case.index[a]),
                            n_pv=n_pv, limits=lim) is not None  # every entry has the overflow guard
        assert check_update(dataclasses.replace(last, objective=last.objective + 1.0), n_shared=len(case.index[a]),
                            n_pv=n_pv, limits=lim) is not None
        if n_pv:
            assert check_update(dataclasses.replace(last, pv=np.full(2 * n_pv, 1e9)), n_shared=len(case.index[a]),
                                n_pv=n_pv, limits=lim) is not None


@pytest.mark.parametrize("lie", ["bias", "objective", "setpoints", "huge"])
def test_an_insider_in_the_simulator_never_yields_converged_with_a_wrong_result(case, lie):
    """The four insiders of the issue, in virtual time (tests/test_adversary.py runs them as processes)."""
    from extods.area.worker import SolveOutput
    from extods.sim.runner import Simulation

    sim = Simulation(case, make_policy("wait-all"))
    area = 2  # 7 PV units, between area 1 and area 3: a biased gamma there still reaches consensus
    worker = sim.workers[area]
    honest = worker.solve

    def insider(tau, lam):
        out = honest(tau, lam)
        sol = out.solution
        if lie == "bias":
            return SolveOutput(dataclasses.replace(sol, gamma=sol.gamma + 0.01), out.pv)
        if lie == "objective":
            return SolveOutput(dataclasses.replace(sol, objective=sol.objective + 1.0), out.pv)
        if lie == "setpoints":
            return SolveOutput(sol, np.full_like(out.pv, 1e9))
        return SolveOutput(dataclasses.replace(sol, gamma=np.full_like(sol.gamma, 1e300)), out.pv)

    worker.solve = insider  # type: ignore[method-assign]
    summary = sim.run()
    assert not summary["converged"]
    assert f"area {area}" in summary["message"]
    rows = sim.setpoint_rows()
    assert all(abs(p) < 1e3 for _, _, _, p, _ in rows)  # never a 1e9 kW setpoint
    for other in (a for a in summary["areas"] if a["area"] != area):
        assert other["implausible"] == 0


def test_the_final_audit_costs_little_and_needs_no_iteration(case):
    from extods.case.bounds import FinalRecompute

    # the coordinator's own model at the starting point: every area's problem solves
    r = FinalRecompute(case)({a: np.zeros(2 * len(p)) for a, p in case.pv_phases.items()},
                             {a: Broadcast(iteration=0, tau=case.tau0[i], lam=np.zeros(len(i)), t1=0.0)
                              for a, i in case.index.items()})
    assert set(r.audit) == set(case.index) and all(x.status == "Solved" for x in r.audit.values())
    # the power flow is at the coordinator's own solves' setpoints, not at the (zero) setpoints it was given
    assert all(np.array_equal(r.setpoints[a], r.audit[a].pv) for a in case.index)
    assert any(np.any(r.audit[a].pv != 0) for a in case.index)
    zero = FinalRecompute(case)({a: np.zeros(2 * len(p)) for a, p in case.pv_phases.items()}, {})
    assert zero.v_min_pu < 0.95 < r.v_min_pu  # PV at zero: the base case's dip below the band; own PV lifts it
    assert sum(r.objective_by_area.values()) > 0


# -- live impairment schedules: one origin for uplink and downlink -----------------------------------
def test_an_agent_counts_its_schedules_from_the_origin_it_is_given(tmp_path):
    import asyncio
    import time

    from extods.net.agent import LiveAgent
    from extods.wire.keys import make_key

    async def main() -> tuple[float, list[str]]:
        loop = asyncio.get_running_loop()
        silent, _ = await loop.create_datagram_endpoint(asyncio.DatagramProtocol, local_addr=("127.0.0.1", 0))
        lines: list[str] = []
        origin = time.time() - 5.0  # the coordinator started 5 s before this agent
        agent = LiveAgent(1, make_key(), silent.get_extra_info("sockname"), schedule_origin_wall_s=origin,
                          log_fn=lines.append)
        task = asyncio.create_task(agent.run())
        while agent._sender is None:
            await asyncio.sleep(0.01)
        schedule_now_s = loop.time() - agent._sender._start_s  # what its link models see as "now"
        agent.stop()
        await asyncio.wait_for(task, 10)
        silent.close()
        return schedule_now_s, lines

    schedule_now_s, lines = asyncio.run(main())
    assert 5.0 <= schedule_now_s < 5.0 + 5.0, "the schedules run from the coordinator's start, not the agent's"
    assert any("impairment schedules count from wall time" in line for line in lines)


def test_the_schedule_origin_goes_on_the_agent_command_line_and_is_checked(tmp_path):
    from extods.cli.agent import main as agent_main
    from extods.net.launch import agent_command
    from extods.wire.keys import make_key, save_key

    cmd = agent_command(2, "127.0.0.1:9", tmp_path / "k", impairment_origin_wall_s=1765650001.25)
    assert cmd[cmd.index("--impairment-origin") + 1] == "1765650001.250000"
    assert "--impairment-origin" not in agent_command(2, "127.0.0.1:9", tmp_path / "k")
    key = tmp_path / "area-2.key"
    save_key(key, make_key())
    for bad in ("nan", "inf", "-1"):
        assert agent_main(["--area", "2", "--coordinator", "127.0.0.1:9", "--key-file", str(key),
                           "--impairment-origin", bad]) == 2


@pytest.mark.slow
def test_extods_run_gives_its_agents_the_coordinators_schedule_origin(tmp_path):
    import re

    from test_live import extods, run_cmd, summary_of, write_case, write_impairment

    config = write_case(tmp_path)
    imp = write_impairment(tmp_path, """
[defaults]
downlink = { dist = "constant", value_s = 0.002 }
uplink = { dist = "constant", value_s = 0.002 }

[[schedule]]
start_s = 1000.0
duration_s = 1.0
extra_delay_s = 0.1
""")
    out = tmp_path / "run"
    res = run_cmd(extods("run", "--config", str(config), "--impairment", str(imp), "--out", str(out), "--quiet"))
    assert res.returncode == 0, res.stdout + res.stderr
    origin = summary_of(out)["schedule_origin_wall_s"]
    for log in sorted((out / "logs").glob("agent-*.log")):
        found = re.findall(r"impairment schedules count from wall time ([0-9.]+)", log.read_text())
        assert found and float(found[0]) == pytest.approx(origin, abs=1e-6), log.name


def test_the_rebroadcast_setting_comes_from_the_config_for_sim_and_live(tmp_path):
    from extods.case.builder import build_coordinator, live_preset
    from extods.case.config import ConfigError, load_config
    from extods.case.prepared import prepare_case
    from extods.sim.runner import Simulation
    from test_sim import DEFAULT

    text = DEFAULT.read_text(encoding="utf-8").replace('"../feeders/', f'"{DEFAULT.parent.parent / "feeders"}/')
    config = tmp_path / "case.toml"
    config.write_text(text + '\n[protocol]\nrebroadcast = "always"\n', encoding="utf-8")
    case = prepare_case(load_config(config))
    policy = make_policy("static", threshold_s=0.2)
    assert Simulation(case, policy).coordinator.rebroadcasting
    assert build_coordinator(case, make_policy("static", threshold_s=0.2), live_preset(case)).rebroadcasting
    config.write_text(text + '\n[protocol]\nrebroadcast = "sometimes"\n', encoding="utf-8")
    with pytest.raises(ConfigError, match=r"protocol\.rebroadcast") as err:
        load_config(config)
    assert len(str(err.value).splitlines()) == 1 and str(config) in str(err.value)


def test_a_policy_that_waits_for_every_area_gets_rebroadcasts_whatever_its_name(case):
    """``[protocol] rebroadcast = "wait-all"`` asks the policy (``waits_for_all``), not its name."""
    from extods.case.builder import build_coordinator, live_preset

    class Patient(StaticThreshold):
        name = "patient"
        waits_for_all = True

    assert case.config.protocol.rebroadcast == "wait-all"
    for policy, expected in ((Patient(threshold_s=5.0), True), (make_policy("wait-all"), True),
                             (make_policy("static", threshold_s=5.0), False)):
        assert build_coordinator(case, policy, live_preset(case)).rebroadcasting is expected


def test_verify_settings_come_from_the_config(case):
    from extods.case.bounds import build_verifier

    cfg = case.config.model_copy(deep=True)
    cfg.verify.implausible_limit = 2
    cfg.verify.v_margin_pu = 0.0
    cfg.verify.audit_gamma_tol = 3e-4
    changed = dataclasses.replace(case, config=cfg)
    v = build_verifier(changed)
    assert v.settings.implausible_limit == 2 and v.settings.audit_gamma_tol == 3e-4
    owned_w = [v.limits[a].shared_hi[i] for a in v.limits for i in range(len(v.limits[a].shared_hi))
               if v.limits[a].shared_hi[i] < 10]
    assert owned_w and max(owned_w) == pytest.approx(1.05**2)  # the band itself, no margin


@pytest.mark.slow
def test_extods_coordinator_prints_the_origin_its_agents_need(tmp_path):
    import re

    from test_live import Live, summary_of, wait_for, write_case, write_impairment

    config = write_case(tmp_path, register_timeout_s=1.0)
    imp = write_impairment(tmp_path, "[[schedule]]\nstart_s = 10.0\nduration_s = 1.0\nextra_delay_s = 0.1\n")
    live = Live(tmp_path)
    try:
        live.make_keys(config)
        coordinator, _port = live.coordinator(config, tmp_path / "out", "--impairment", str(imp))
        wait_for(lambda: coordinator.poll() is not None, 60, "the registration timeout", children=[coordinator])
        printed = re.findall(r"start agents with --impairment-origin ([0-9.]+)", coordinator.log_text())
        assert printed and float(printed[0]) == pytest.approx(summary_of(tmp_path / "out")["schedule_origin_wall_s"],
                                                              abs=1e-6)
    finally:
        live.close()


def test_recorder_memory_stays_bounded_over_many_delay_samples_with_the_same_means():
    """A long ``--serve`` adds delay samples forever: the tallies keep running means, not every sample."""
    from extods.protocol.recorder import RECENT_D, RunRecorder

    rec = RunRecorder([1])
    n = 5 * RECENT_D
    for i in range(n):
        rec.delay_sample(1, rtt_s=0.01 * i, t_lo_s=0.5, d_s=0.01 * i + 0.5, hold_s=float("nan"))
    t = rec.tallies[1]
    assert len(t.recent_d) == RECENT_D and len(vars(t.rtt)) == 2  # a count and a sum, whatever n
    assert rec.recent_d(1, 10) == pytest.approx([0.01 * i + 0.5 for i in range(n - 10, n)])
    stats = rec.area_statistics(1, clock_offset_s=0.0, objective=0.0, pv_count=0, setpoints=())
    assert stats.rtt_mean_s == pytest.approx(0.01 * (n - 1) / 2)
    assert stats.d_mean_s == pytest.approx(0.01 * (n - 1) / 2 + 0.5) and stats.t_lo_mean_s == pytest.approx(0.5)
    assert np.isnan(stats.agent_hold_mean_s)  # only NaN added: no finite value, NaN as before


def test_measurement_answers_keep_only_the_latest_period():
    """One MeasureRequest per period over a long ``--serve``: the answers of earlier periods are not kept."""
    import collections

    from extods.protocol.period_transfer import MeasurementRequests
    from extods.wire.messages import Measurement

    m = MeasurementRequests(CoordinatorSettings(), counters=collections.Counter(), configured=lambda a: True,
                            areas=(1, 2))
    for p in range(50):
        m.begin(float(p), p, 1.7e9 + 900.0 * p, 900.0, 2.0)
        m.on_measurement(1, Measurement(p, b"x"))
        m.end()
    assert m.answers == {49: {1: b"x"}}


def test_the_audits_gamma_tolerance_follows_from_the_solvers_gap_and_rho():
    """2 sqrt(2 g max(1, |f|) / rho) per entry: at Clarabel's 1e-8 and rho 50, 4e-5 (the sub-tolerance lie of
    9e-5 is outside it, the 1e-5 another Clarabel setting gives is inside); looser when "AlmostSolved" or at a
    smaller rho, and the [verify] value replaces it."""
    s = VerifySettings()
    tol = gamma_tolerance(s, "Solved", 0.1, np.array([50.0, 5.0]))
    assert tol[0] == pytest.approx(4e-5) and tol[1] == pytest.approx(4e-5 * np.sqrt(10))
    assert 1e-5 < tol[0] < 9e-5
    assert gamma_tolerance(s, "AlmostSolved", 0.1, np.array([50.0]))[0] > 1e-3
    assert gamma_tolerance(s, "Solved", 10.0, np.array([50.0]))[0] == pytest.approx(4e-5 * np.sqrt(10))
    fixed = VerifySettings(audit_gamma_tol=3e-4)
    assert list(gamma_tolerance(fixed, "Solved", 0.1, np.array([50.0, 5.0]))) == [3e-4, 3e-4]


def test_an_update_claiming_an_iteration_not_yet_broadcast_ends_the_wait_for_its_area_at_once():
    """An insider's header names iteration k + 1000: counted, the area's (area, k) is implausible and the
    wait-all window closes as soon as the other area answered (no wait for the 30 s ceiling); its last used
    update stands in. Five in a row end the run as implausible updates do."""
    d = start(make_policy("wait-all"))
    m = d.machine
    for n in range(1, 5):
        k = m.k
        t0 = d.now
        assert update(d, 1, at=t0 + 0.01, iteration=k + 1000) == []
        assert m.counters["wrong_iteration"] == n and m.k == k  # still waiting for area 2
        acts = update(d, 2, at=t0 + 0.02)
        assert m.k == k + 1 and sends(acts, Broadcast)  # the window closed at once: the next broadcast
    _, rows = m.drain_records()
    assert [(r.k, r.outcome) for r in rows if r.area == 1] == [(k, "implausible") for k in range(4)]
    assert m.statistics().area(1).implausible == 4 and m.window.areas[1].used_input is None
    acts = update(d, 1, at=d.now + 0.01, iteration=m.k + 1)
    assert m.outcome.status == "implausible" and "not yet broadcast" in m.outcome.message
    assert sends(acts, FinalSetpoints)


def test_a_setpoints_ack_with_the_wrong_count_is_not_taken_as_the_ack():
    """SetpointsAck ``count`` must be the number of rows sent (area 1: one PV phase, area 2: none): a wrong
    one is counted and the setpoints keep being resent; the right one ends the run."""
    from extods.protocol.events import Stop
    from extods.wire.messages import SetpointsAck, Shutdown

    d = start(make_policy("static", threshold_s=0.2), settings=CoordinatorSettings(epsilon=1.0, max_iter=5))
    m = d.machine
    _converge(d)
    assert m.phase == "finishing"
    assert m.on_message(d.now, 1, SetpointsAck(count=7)) == []
    assert m.on_message(d.now, 2, SetpointsAck(count=0)) == []  # area 1 has not acked: no shutdown yet
    assert m.counters["bad_setpoints_ack"] == 1
    resent = m.on_timer(d.now + m.settings.final_retransmit_s)
    assert [s.to for s in sends(resent, FinalSetpoints)] == [1]
    acts = m.on_message(d.now, 1, SetpointsAck(count=1))
    assert sends(acts, Shutdown) and any(isinstance(a, Stop) for a in acts)


def test_an_agents_claimed_drop_counts_are_clamped_and_flagged():
    from extods.protocol.verify import MAX_CLAIMED_DROPS, claimed_drops

    assert claimed_drops((("bad_tag", 3), ("duplicate", 1))) == ({"bad_tag": 3, "duplicate": 1}, False)
    assert claimed_drops((("bad_tag", 4_000_000_000), ("stale", -5))) == (
        {"bad_tag": MAX_CLAIMED_DROPS, "stale": 0}, True)
