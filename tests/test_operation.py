"""Continuous operation (issue 12): period data without rebuild, the period message, warm start, fallback."""

from __future__ import annotations

import dataclasses
import json
import math
import signal
from pathlib import Path

import numpy as np
import pytest

from extods.area.payload import build_payload
from extods.area.worker import AreaWorker
from extods.case.config import load_config
from extods.case.prepared import prepare_case
from extods.operation.area_data import PeriodDataBuilder
from extods.protocol.period_data import PeriodData, decode_period, encode_period
from extods.wire.codec import Codec
from extods.wire.keys import make_key
from extods.wire.messages import PeriodAck, PeriodChunk

ROOT = Path(__file__).resolve().parents[1]
SMARTDS = ROOT / "configs" / "smartds_4area.toml"


def _scaled(feeder, load: float, kvar: float, pv: float):
    out = feeder.model_copy(deep=True)
    for x in out.loads:
        x.kw = [v * load for v in x.kw]
        x.kvar = [v * kvar for v in x.kvar]
    for unit in out.pvs:
        unit.kw_available *= pv
    return out


@pytest.fixture(scope="module")
def smartds_case():
    return prepare_case(load_config(SMARTDS))


def test_period_data_updates_the_same_solver_and_equals_a_fresh_build(smartds_case):
    case = smartds_case
    period_feeder = _scaled(case.feeder, 0.6, 0.5, 0.4)
    builder = PeriodDataBuilder(case.feeder, case.specs, case.payloads, case.limits)
    data = builder.period_data(3, 1.7e9, 900.0, period_feeder)
    assert all(d.changes > 0 for d in data.values())
    for a, spec in case.specs.items():
        worker = AreaWorker()
        assert worker.build(case.payloads[a]) is None
        solver = worker.problem._solver
        before = worker.solve(case.tau0[case.index[a]], np.zeros(worker.problem.n_shared))
        assert worker.update(encode_period(data[a])) is None  # through the wire form
        assert worker.problem._solver is solver and worker.problem.data_updates == 1 and worker.period == 3
        fresh = AreaWorker()
        payload = build_payload(period_feeder, spec, rho=case.config.admm.payload_rho, limits=case.limits,
                                pv_phases=case.pv_phases[a])
        assert fresh.build(payload) is None
        tau = case.tau0[case.index[a]]
        lam = np.random.default_rng(a).normal(size=len(tau)) * 1e-3
        got, want = worker.solve(tau, lam), fresh.solve(tau, lam)
        assert got.solution.ok and want.solution.ok
        np.testing.assert_allclose(got.solution.gamma, want.solution.gamma, atol=1e-8)
        assert got.solution.objective == pytest.approx(want.solution.objective, rel=1e-7, abs=1e-10)
        np.testing.assert_allclose(got.pv, want.pv, atol=1e-4)
        if len(got.pv):  # less PV available: the new bounds bind
            assert not np.allclose(got.pv, before.pv)


def test_bad_period_data_is_refused_and_the_problem_keeps_its_data(smartds_case):
    case = smartds_case
    worker = AreaWorker()
    assert worker.build(case.payloads[1]) is None
    m = len(worker.config.payload.qp.b_eq)
    bad = PeriodData(1, 0.0, 900.0, [m], [1.0], [], [], [], [])
    assert "outside" in worker.update(encode_period(bad))
    assert worker.update(b"\x91\x01").startswith("ValueError")
    n = worker.config.payload.qp.n
    inf_to_finite = int(np.flatnonzero(~np.isfinite(worker.config.payload.qp.ub))[0])
    assert "finite" in worker.update(encode_period(PeriodData(1, 0.0, 900.0, [], [], [inf_to_finite], [2.0], [], [])))
    assert worker.problem.data_updates == 0 and worker.period is None and n > 0


def test_period_data_and_its_messages_round_trip():
    data = PeriodData(7, 1765650000.0, 900.0, [0, 5], [0.25, -1.5], [9], [0.125], [], [])
    assert decode_period(encode_period(data)) == data
    key = make_key()
    coord, agent = Codec(sender_id=0, keys={2: key}), Codec(sender_id=2, keys={2: key})
    coord.open_session(2, b"a" * 16, b"c" * 16)
    agent.open_session(0, b"a" * 16, b"c" * 16)
    chunk = PeriodChunk(period=7, index=0, count=1, data=encode_period(data))
    assert agent.decode(coord.encode(chunk, to=2)).message == chunk
    ack = PeriodAck(period=7, below=1, ready=True)
    assert coord.decode(agent.encode(ack, to=0)).message == ack


# ---------------------------------------------------------------------------------- the period loop


def _day(case, **kw):
    from extods.operation.loop import DaySettings, OperationDay

    settings = DaySettings.from_section(case.config.operation, periods=kw.pop("periods", 3))
    settings = dataclasses.replace(settings, baselines=False, **kw)
    return OperationDay(case, settings, ac=False)


def _sim_with(case, day, impairment=None):
    """The simulator driving a day's machine (with its period session); returns both."""
    from extods.case.builder import build_coordinator, sim_preset
    from extods.policy import make_policy
    from extods.sim.runner import Simulation

    policy = make_policy("wait-all")
    machine = build_coordinator(case, policy, sim_preset(0.0), session=day.new_session(), verifier=day.verifier)
    sim = Simulation(case, policy, impairment, machine=machine, seed=1)
    sim.start_machines()
    assert sim.run_until(lambda: machine.session.waiting_for_period)
    return sim, machine


def _period(sim, machine, day, p, deadline_s):
    from extods.sim.runner import COORDINATOR

    session = machine.session
    sim.act(COORDINATOR, session.begin_period(sim.now, p, day.prepare(p), deadline_s=deadline_s,
                                              warm=day.settings.warm_start))
    assert sim.run_until(lambda: session.waiting_for_period)
    return session.outcomes[-1]


def _constant_delay(value_s: float):
    """An impairment under which every datagram, either way, takes ``value_s`` of virtual time."""
    from extods.impairment import Impairment

    return Impairment.from_dict({"defaults": {"downlink": {"dist": "constant", "value_s": value_s},
                                              "uplink": {"dist": "constant", "value_s": value_s}}})


def test_a_missed_deadline_applies_the_fallback_never_unconverged_values(smartds_case):
    """Virtual time is the fake clock: every datagram takes 0.2 s, so an iteration takes 0.4 s of it."""
    slow = _constant_delay(0.2)
    day = _day(smartds_case)
    sim, machine = _sim_with(smartds_case, day, slow)
    first = _period(sim, machine, day, 0, deadline_s=1e5)
    assert first.converged and first.fallback_used == "" and first.iterations > 5
    converged_rows = first.setpoints
    second = _period(sim, machine, day, 1, deadline_s=2.0)  # about 5 iterations fit: not enough
    assert not second.converged and second.status == "deadline" and second.fallback_used == "hold"
    assert 1 <= second.iterations <= 6
    assert second.setpoints == converged_rows  # the last converged setpoints ...
    unconverged = {a: machine.solved_setpoints(a) for a in machine.area_ids}
    assert any(unconverged[a] != converged_rows[a] for a in machine.area_ids)  # ... not the iterate of the period
    for a in machine.area_ids:
        assert sim.applied[a].converged is False and sim.applied[a].setpoints == converged_rows[a]
    machine.session.fallback = "volt-var"
    third = _period(sim, machine, day, 2, deadline_s=2.0)
    assert third.fallback_used == "volt-var" and all(rows == () for rows in third.setpoints.values())
    assert all(sim.applied[a].setpoints == () and not sim.applied[a].converged for a in machine.area_ids)
    assert machine.counters["period_deadline"] == 2


def test_the_first_period_falls_back_to_volt_var_when_nothing_converged_yet(smartds_case):
    slow = _constant_delay(0.2)
    day = _day(smartds_case)
    sim, machine = _sim_with(smartds_case, day, slow)
    first = _period(sim, machine, day, 0, deadline_s=1.0)
    assert not first.converged and first.fallback_used == "volt-var"
    assert all(rows == () for rows in first.setpoints.values())


def test_warm_start_carries_tau_lambda_and_needs_fewer_iterations(smartds_case):
    day = _day(smartds_case)
    sim, machine = _sim_with(smartds_case, day)
    its = [_period(sim, machine, day, p, deadline_s=1e5).iterations for p in range(3)]
    cold_day = _day(smartds_case, warm_start=False)
    sim2, cold_machine = _sim_with(smartds_case, cold_day)
    cold = [_period(sim2, cold_machine, cold_day, p, deadline_s=1e5).iterations for p in range(3)]
    assert its[0] == cold[0]  # the same first period
    assert max(its[1:]) < min(cold[1:])
    assert all(o.converged for o in machine.session.outcomes + cold_machine.session.outcomes)


def test_extods_operate_sim_writes_the_contract_files(tmp_path):
    from extods.cli.main import main
    from extods.results.operation import PERIOD_COLUMNS, read_periods_csv

    out = tmp_path / "day"
    assert main(["operate", "--config", str(SMARTDS), "--periods", "3", "--out", str(out), "--quiet",
                 "--compare-cold"]) == 0
    header = (out / "periods.csv").read_text().splitlines()[0].split(",")
    assert tuple(header[: len(PERIOD_COLUMNS)]) == PERIOD_COLUMNS
    rows = read_periods_csv(out / "periods.csv")
    assert [int(r["period"]) for r in rows] == [0, 1, 2] and all(r["converged"] == "1" for r in rows)
    for r in rows:
        assert float(r["objective"]) == pytest.approx(float(r["centralized_objective"]), rel=1e-3)
        assert r["fallback_used"] == ""
    summary = json.loads((out / "operation_summary.json").read_text())
    ws = summary["warm_start"]
    assert ws["iterations_first"] == int(rows[0]["iterations"]) and ws["cold_iterations_median"] is not None
    assert ws["iterations_median"] < ws["cold_iterations_median"]
    assert summary["periods_run"] == 3 and summary["converged_periods"] == 3
    assert (out / "iterations.csv").is_file() and (out / "cold" / "periods.csv").is_file()


def test_live_operate_with_agent_processes_matches_the_simulator(tmp_path):
    """Real agent processes on loopback, one session for three periods: per-period iterations and objectives as
    in virtual time (wait-all: the iterates do not depend on the timing)."""
    from extods.cli.main import main
    from extods.results.operation import read_periods_csv

    live, sim = tmp_path / "live", tmp_path / "sim"
    common = ["--config", str(SMARTDS), "--periods", "3", "--policy", "wait-all", "--quiet", "--no-plots"]
    assert main(["operate", *common, "--mode", "live", "--out", str(live)]) == 0
    assert main(["operate", *common, "--out", str(sim)]) == 0
    got, want = read_periods_csv(live / "periods.csv"), read_periods_csv(sim / "periods.csv")
    assert len(got) == len(want) == 3
    for g, w in zip(got, want, strict=True):
        assert g["converged"] == w["converged"] == "1"
        assert g["iterations"] == w["iterations"]
        assert float(g["objective"]) == pytest.approx(float(w["objective"]), rel=1e-9)
    summary = json.loads((live / "operation_summary.json").read_text())
    assert summary["mode"] == "live" and summary["status"] == "done" and summary["periods_run"] == 3
    sessions = [line for a in (1, 2, 3, 4) for line in (live / "logs" / f"agent-{a}.log").read_text().splitlines()
                if "registered with" in line]
    assert len(sessions) == 4  # one session per agent for the whole day


def test_the_agents_measurement_hook_replaces_the_profile_where_agent_ranks_first(tmp_path):
    """Every simulated agent's default hook reads a local CSV (class columns: all its loads, all its PV units);
    with "agent" first in the precedence those values are the period's inputs."""
    from extods.policy import make_policy
    from extods.results.operation import read_periods_csv
    from extods.runtime.sim_day import run_sim_day

    (tmp_path / "meters.csv").write_text("period,loads,pvs\n0,0.5,0.25\n1,0.6,0.5\n", encoding="utf-8")
    text = SMARTDS.read_text(encoding="utf-8").replace('feeder = "../feeders/smartds.json"',
                                                       f'feeder = "{ROOT / "feeders" / "smartds.json"}"')
    text += '\n[operation]\nagent_profile = "meters.csv"\n[operation.profiles]\nprecedence = ["agent", "loadshapes"]\n'
    (tmp_path / "case.toml").write_text(text, encoding="utf-8")
    cfg = load_config(tmp_path / "case.toml")
    case = prepare_case(cfg)
    day = _day(case, periods=2)
    assert day.settings.measure and day.settings.agent_profile is not None
    seen = []
    summary = run_sim_day(case, make_policy("wait-all"), day, out_dir=tmp_path / "out", plots=False,
                          on_period=lambda row: seen.append(dict(day.inputs.sources)))
    assert summary["converged_periods"] == 2
    assert all(set(s.values()) == {"agent"} for s in seen)  # every load and PV unit measured
    base = {x.name: x for x in case.feeder.loads}
    name = next(iter(base))
    assert day.inputs.load_kw[name] == pytest.approx([v * 0.6 for v in base[name].kw])
    pv = case.feeder.pvs[0]
    assert day.inputs.pv_kw_available[pv.name] == pytest.approx(0.5 * pv.kw_available)
    rows = read_periods_csv(tmp_path / "out" / "periods.csv")
    assert [r["measured_areas"] for r in rows] == ["4", "4"]


def test_a_late_period_hands_the_inverters_back_to_volt_var_and_the_ac_check_solves_that(tmp_path):
    from extods.cli.main import main
    from extods.results.operation import read_periods_csv

    slow = tmp_path / "slow.toml"
    slow.write_text('[defaults]\ndownlink = { dist = "constant", value_s = 0.2 }\n'
                    'uplink = { dist = "constant", value_s = 0.2 }\n', encoding="utf-8")
    out = tmp_path / "day"
    assert main(["operate", "--config", str(SMARTDS), "--periods", "2", "--impairment", str(slow), "--deadline-s",
                 "1.0", "--fallback", "volt-var", "--out", str(out), "--quiet", "--no-plots"]) == 0
    rows = read_periods_csv(out / "periods.csv")
    assert [r["fallback_used"] for r in rows] == ["volt-var", "volt-var"]
    for r in rows:
        assert r["converged"] == "0" and r["status"] == "deadline" and r["objective"] == ""
        assert float(r["ac_v_max_pu"]) == pytest.approx(float(r["voltvar_v_max_pu"]))  # the curve, in OpenDSS
        assert int(r["ac_nodes_outside"]) == int(r["voltvar_nodes_outside"])
    summary = json.loads((out / "operation_summary.json").read_text())
    assert summary["fallback_periods"] == {"hold": 0, "volt-var": 2} and summary["converged_periods"] == 0


def test_ac_correction_in_the_loop_pulls_the_dispatch_back_into_the_band_on_ieee34(tmp_path):
    """IEEE 34's LinDist3Flow error is large (its lowest voltage 0.95 in the model is 0.933 in OpenDSS): with
    the correction the next periods' linear model is re-anchored at the AC voltages and the dispatch moves up."""
    from extods.cli.main import main
    from extods.results.operation import read_periods_csv

    cfg = ROOT / "configs" / "ieee34_3area.toml"
    runs = {}
    for flag in ("--ac-correction", "--no-ac-correction"):
        out = tmp_path / flag
        assert main(["operate", "--config", str(cfg), "--periods", "3", flag, "--out", str(out), "--quiet",
                     "--no-plots"]) == 0
        runs[flag] = read_periods_csv(out / "periods.csv")
    plain, corrected = runs["--no-ac-correction"], runs["--ac-correction"]

    def gap(r):  # the linear model's error at its own lowest voltage
        return abs(float(r["linear_v_min_pu"]) - float(r["ac_v_min_pu"]))

    assert gap(plain[0]) > 0.01 and gap(plain[2]) > 0.01  # uncorrected, it stays off
    assert gap(corrected[2]) < 0.2 * gap(corrected[0])
    assert float(corrected[2]["ac_v_min_pu"]) > float(plain[2]["ac_v_min_pu"]) + 0.01
    assert int(corrected[2]["ac_nodes_outside"]) < int(plain[2]["ac_nodes_outside"])
    assert float(corrected[1]["ac_v_min_pu"]) > float(plain[1]["ac_v_min_pu"]) + 0.01  # from the first correction
    summary = json.loads((tmp_path / "--ac-correction" / "operation_summary.json").read_text())
    # the offset starts from the model's own fixed point at the applied setpoints (ac_check.iterated_start, as
    # `extods powerflow --iterate`), which takes up most of the linear error: the offset left is smaller
    assert summary["ac_correction"] is True and summary["ac_correction_max_offset"]["first"] > 1e-3


def test_serve_runs_periods_with_external_agents_until_sigterm(tmp_path):
    """``extods-coordinator --serve --replay`` with agent processes started apart; SIGTERM ends the day in order:
    the agents are told, periods.csv holds every finished period, operation_summary.json says interrupted."""
    import signal
    import subprocess
    import sys
    import time

    from extods.net.launch import agent_command, spawn
    from extods.results.operation import read_periods_csv

    keys, out = tmp_path / "keys", tmp_path / "out"
    res = subprocess.run([sys.executable, "-c", "import sys; from extods.cli.main import main; sys.exit(main())",
                          "keys", "--config", str(SMARTDS), "--out", str(keys)], capture_output=True, text=True,
                         timeout=120, check=False)
    assert res.returncode == 0, res.stderr
    coord = spawn([sys.executable, "-m", "extods.cli.coordinator", "--config", str(SMARTDS), "--serve", "--replay",
                   "--key-dir", str(keys), "--out", str(out), "--port", "0", "--host", "127.0.0.1", "--quiet"],
                  name="coordinator", log_path=tmp_path / "coordinator.log")
    children = [coord]
    try:
        deadline = time.monotonic() + 120
        port = None
        while port is None and time.monotonic() < deadline:
            for line in coord.log_text().splitlines():
                if "listening on udp " in line:
                    port = int(line.split("listening on udp ", 1)[1].split(";")[0].rsplit(":", 1)[1])
            assert coord.poll() is None, coord.log_text()
            time.sleep(0.05)
        assert port is not None
        for a in (1, 2, 3, 4):
            cmd = agent_command(a, f"127.0.0.1:{port}", keys / f"area-{a}.key", seed=a, hello_interval_s=0.3)
            children.append(spawn(cmd, name=f"agent-{a}", log_path=tmp_path / f"agent-{a}.log"))
        while time.monotonic() < deadline and len(read_periods_csv(out / "periods.csv")
                                                   if (out / "periods.csv").is_file() else []) < 3:
            assert coord.poll() is None, coord.log_text()
            time.sleep(0.1)
        coord.signal_group(signal.SIGTERM)
        assert coord.wait(60) == 143, coord.log_text()
        for agent in children[1:]:  # told by the coordinator: they leave by themselves
            assert agent.wait(30) == 0, agent.log_text()
    finally:
        for child in children:
            child.stop(grace_s=2.0)
    rows = read_periods_csv(out / "periods.csv")
    summary = json.loads((out / "operation_summary.json").read_text())
    assert len(rows) >= 3 and summary["status"] == "interrupted" and summary["periods_run"] == len(rows)
    assert all(r["converged"] == "1" for r in rows) and "SIGTERM" in summary["message"]
    for agent in children[1:]:  # every agent's hook ran for every finished period, changed setpoints or not
        logged = agent.log_text()
        assert all(f"final setpoints of period {r['period']} (" in logged for r in rows), logged


def test_a_missing_agent_is_reported_the_period_falls_back_and_it_rejoins_the_next(smartds_case):
    """Area 2's agent is silent during period 1 (its datagrams are dropped): the period waits for it as the policy
    says (wait-all: until the deadline), holds the last setpoints and names it; in period 2 it is back."""
    day = _day(smartds_case, ready_timeout_s=0.5)
    sim, machine = _sim_with(smartds_case, day)
    assert _period(sim, machine, day, 0, deadline_s=60.0).converged
    sim.endpoints[2].stopped = True  # the agent hears nothing and says nothing
    missed = _period(sim, machine, day, 1, deadline_s=5.0)
    assert not missed.converged and missed.status == "deadline" and missed.missing == (2,)
    assert missed.fallback_used == "hold" and missed.setpoints == machine.session.outcomes[0].setpoints
    assert machine.counters["period_missing_areas"] == 1
    sim.endpoints[2].stopped = False
    back = _period(sim, machine, day, 2, deadline_s=60.0)
    assert back.converged and back.missing == () and back.fallback_used == ""
    assert sim.agents[2].period == 2 and sim.agents[2].sessions == 1  # the same session, the new period's data


def test_a_restarted_agent_registers_again_mid_day_and_gets_the_current_periods_data(smartds_case):
    from extods.area.worker import AreaWorker
    from extods.protocol.agent import AgentMachine

    day = _day(smartds_case)
    sim, machine = _sim_with(smartds_case, day)
    first = _period(sim, machine, day, 0, deadline_s=60.0)
    assert first.converged
    # area 3's agent process restarts: a fresh machine (new nonce), no problem built, no session
    sim.endpoints[3].codec.close_session(0)
    sim.agents[3] = AgentMachine(3, nonce=bytes(range(16)))
    sim.workers[3] = AreaWorker()
    sim.act(3, sim.agents[3].start(sim.now))
    second = _period(sim, machine, day, 1, deadline_s=60.0)
    assert second.converged and machine.counters["reregistered"] == 1
    assert sim.agents[3].period == 1 and sim.workers[3].problem.data_updates == 1
    assert second.missing == ()  # configured again and given period 1's data before the period iterated


# ---------------------------------------------------------------------------------- the agent machine


def test_agent_machine_collects_period_chunks_defers_them_past_a_running_solve_and_acks_ready():
    from extods.protocol.events import Measure, Send, StartSolve, UpdateArea
    from extods.wire.messages import Broadcast, LocalUpdate, Measurement, MeasureRequest
    from test_protocol import configured_agent

    agent = configured_agent()
    acts = agent.on_message(1.0, Broadcast(iteration=0, tau=np.zeros(2), lam=np.zeros(2), t1=0.0))
    assert any(isinstance(a, StartSolve) for a in acts)  # busy with iteration 0
    first = agent.on_message(1.1, PeriodChunk(period=1, index=1, count=2, data=b"bb"))
    assert [a.message for a in first] == [PeriodAck(1, 0, (1,), ready=False)]
    done = agent.on_message(1.2, PeriodChunk(period=1, index=0, count=2, data=b"aa"))
    assert [a.message for a in done if isinstance(a, Send)] == [PeriodAck(1, 2, ready=False)]
    assert not any(isinstance(a, UpdateArea) for a in done)  # a solve runs: the data waits for it
    acts = agent.solve_finished(1.3, gamma=np.zeros(2), objective=0.0, status="Solved", t_lo_s=0.1)
    assert isinstance(acts[0].message, LocalUpdate)
    update = [a for a in acts if isinstance(a, UpdateArea)]
    assert update == [UpdateArea(1, b"aabb")] and agent.state == "updating"
    # a broadcast of the new period while the data is applied waits for it
    assert agent.on_message(1.35, Broadcast(iteration=1, tau=np.ones(2), lam=np.zeros(2), t1=0.0)) == []
    acts = agent.area_updated(1.4, 1, ok=True)
    assert acts[0].message == PeriodAck(1, 2, ready=True) and agent.period == 1
    assert [a.iteration for a in acts if isinstance(a, StartSolve)] == [1]
    # a repeated chunk (a lost ack) is answered ready; an older period's chunk is dropped
    agent.solve_finished(1.5, gamma=np.ones(2), objective=0.0, status="Solved", t_lo_s=0.1)
    assert agent.on_message(1.6, PeriodChunk(period=1, index=0, count=2, data=b"aa"))[0].message.ready
    assert agent.on_message(1.7, PeriodChunk(period=0, index=0, count=1, data=b"zz")) == []
    assert agent.counters["stale_period"] == 1
    # bad data: the agent stays ready with its old data and acks without ready
    agent.on_message(1.8, PeriodChunk(period=2, index=0, count=1, data=b"??"))
    acts = agent.area_updated(1.9, 2, ok=False, error="ValueError: bad")
    assert acts[0].message == PeriodAck(2, 1, ready=False) and agent.period == 1
    assert agent.counters["period_failed"] == 1
    # measurements: the hook once per period, a repeated request answered from the first answer
    acts = agent.on_message(2.0, MeasureRequest(period=3, t_start=1.7e9, period_s=900.0))
    assert acts == [Measure(3, 1.7e9, 900.0)]
    assert agent.on_message(2.1, MeasureRequest(period=3, t_start=1.7e9, period_s=900.0)) == []  # still measuring
    assert agent.measured(2.2, 3, b"\x80")[0].message == Measurement(3, b"\x80")
    assert agent.on_message(2.3, MeasureRequest(period=3, t_start=1.7e9, period_s=900.0))[0].message == \
        Measurement(3, b"\x80")


def test_measurements_decode_strictly_and_the_csv_hook_reports_only_what_its_file_names(smartds_case, tmp_path):
    from extods.area.payload import subfeeder
    from extods.operation.measure import CsvMeasurement, decode_measurement, encode_measurement

    data = encode_measurement(load_kw={"l1": [1.0, 2.0]}, pv_kw_available={"pv": 3.5})
    assert decode_measurement(data) == {"load_kw": {"l1": [1.0, 2.0]}, "load_kvar": {}, "pv_kw_available": {"pv": 3.5}}
    assert decode_measurement(b"") == {"load_kw": {}, "load_kvar": {}, "pv_kw_available": {}}
    for bad in (b"\xc1", encode_measurement(load_kw={"l1": [1.0]})[:-1]):
        with pytest.raises(ValueError):
            decode_measurement(bad)
    import msgpack

    with pytest.raises(ValueError, match="finite"):
        decode_measurement(msgpack.packb({"load_kw": {"l1": [float("nan")]}}))
    area = subfeeder(smartds_case.feeder, smartds_case.specs[1])
    own = area.loads[0].name
    (tmp_path / "meter.csv").write_text(f"period,{own}\n0,0.5\n", encoding="utf-8")
    got = decode_measurement(CsvMeasurement(tmp_path / "meter.csv")(area, 0, 1.7e9, 900.0))
    assert got["load_kw"] == {own: pytest.approx([0.5 * v for v in area.loads[0].kw])}
    assert got["pv_kw_available"] == {}  # the file names no PV unit: the coordinator's sources stand


def test_a_profile_that_cannot_be_read_is_one_line_and_exit_2(tmp_path, capsys):
    from extods.cli.main import main

    text = (ROOT / "configs" / "ieee123_5area_day.toml").read_text(encoding="utf-8")
    text = text.replace('feeder = "../feeders/ieee123.json"', f'feeder = "{ROOT / "feeders" / "ieee123.json"}"')
    text = text.replace('csv = "profiles/ieee123_day.csv"', 'csv = "missing.csv"')
    (tmp_path / "day.toml").write_text(text, encoding="utf-8")
    assert main(["operate", "--config", str(tmp_path / "day.toml"), "--periods", "1", "--out",
                 str(tmp_path / "out"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert "missing.csv" in err and "Traceback" not in err and len(err.splitlines()) == 1


def test_live_agents_measure_with_their_local_profile_as_the_simulated_ones_do(tmp_path):
    """``"agent"`` first: every agent process reads meters.csv (extods-agent --profile) when asked; the live day
    uses those values and matches the simulator's day with the same hook."""
    from extods.cli.main import main
    from extods.results.operation import read_periods_csv

    (tmp_path / "meters.csv").write_text("period,loads,pvs\n0,0.7,0.3\n1,0.8,0.6\n", encoding="utf-8")
    text = SMARTDS.read_text(encoding="utf-8").replace('feeder = "../feeders/smartds.json"',
                                                       f'feeder = "{ROOT / "feeders" / "smartds.json"}"')
    text += '\n[operation]\nagent_profile = "meters.csv"\n[operation.profiles]\nprecedence = ["agent", "loadshapes"]\n'
    (tmp_path / "case.toml").write_text(text, encoding="utf-8")
    common = ["--config", str(tmp_path / "case.toml"), "--periods", "2", "--quiet", "--no-plots"]
    assert main(["operate", *common, "--mode", "live", "--out", str(tmp_path / "live")]) == 0
    assert main(["operate", *common, "--out", str(tmp_path / "sim")]) == 0
    got, want = read_periods_csv(tmp_path / "live" / "periods.csv"), read_periods_csv(tmp_path / "sim" / "periods.csv")
    assert [r["measured_areas"] for r in got] == ["4", "4"] == [r["measured_areas"] for r in want]
    for g, w in zip(got, want, strict=True):
        assert g["iterations"] == w["iterations"] and g["converged"] == "1"
        assert float(g["objective"]) == pytest.approx(float(w["objective"]), rel=1e-9)


def test_a_simulated_day_cut_short_by_a_signal_still_writes_its_summary(tmp_path):
    """SIGINT/SIGTERM (cli.signals.Interrupted, a KeyboardInterrupt) after two periods: periods.csv keeps both,
    operation_summary.json says interrupted, and the interruption goes on to the command (exit 130/143)."""
    from extods.cli.signals import Interrupted
    from extods.policy import make_policy
    from extods.results.operation import read_periods_csv
    from extods.runtime.sim_day import run_sim_day

    case = prepare_case(load_config(SMARTDS))
    day = _day(case, periods=5)
    done = []

    def interrupt_after_two(row: object) -> None:
        done.append(row)
        if len(done) == 2:
            raise Interrupted(signal.SIGTERM)

    with pytest.raises(Interrupted):
        run_sim_day(case, make_policy("wait-all"), day, out_dir=tmp_path / "out", plots=False,
                    on_period=interrupt_after_two)
    summary = json.loads((tmp_path / "out" / "operation_summary.json").read_text(encoding="utf-8"))
    assert summary["status"] == "interrupted" and "SIGTERM" in summary["message"]
    assert summary["periods_run"] == 2
    assert len(read_periods_csv(tmp_path / "out" / "periods.csv")) == 2


def test_agent_machine_forgets_its_measurements_with_a_new_configuration():
    """A restarted coordinator numbers its periods from 0 again: the old answer must not be sent for its
    period 0, and a hook still running for the old one must not block the same period number forever."""
    from extods.protocol.events import BuildArea, Measure
    from extods.wire.messages import ConfigChunk, Measurement, MeasureRequest
    from test_protocol import configured_agent

    agent = configured_agent()
    assert agent.on_message(1.0, MeasureRequest(period=0, t_start=1.7e9, period_s=900.0)) == [Measure(0, 1.7e9, 900.0)]
    assert agent.measured(1.1, 0, b"\x80")[0].message == Measurement(0, b"\x80")
    assert agent.on_message(1.2, MeasureRequest(period=5, t_start=1.7e9, period_s=900.0)) == [Measure(5, 1.7e9, 900.0)]
    acts = agent.on_message(2.0, ConfigChunk(config_id=10, index=0, count=1, data=b"new"))  # before the hook answers
    assert any(isinstance(a, BuildArea) for a in acts)
    agent.area_built(2.1, ok=True)
    assert agent.measured(2.2, 5, b"\x81") == []  # the old configuration's hook result is dropped
    assert agent.on_message(3.0, MeasureRequest(period=0, t_start=1.8e9, period_s=900.0)) == [Measure(0, 1.8e9, 900.0)]
    assert agent.on_message(3.1, MeasureRequest(period=5, t_start=1.8e9, period_s=900.0)) == [Measure(5, 1.8e9, 900.0)]


@pytest.mark.parametrize("value", ["0", "-5", "nan", "inf", "soon"])
def test_operate_deadline_flag_is_checked_like_the_config_field(value, tmp_path, capsys):
    """``--deadline-s`` overrides [operation] deadline_s (gt=0) through model_copy, which validates nothing:
    the flag itself must refuse a deadline that is not a positive number of seconds, in one line."""
    from extods.cli.main import main

    with pytest.raises(SystemExit) as exc:
        main(["operate", "--config", str(SMARTDS), "--periods", "1", "--deadline-s", value,
              "--out", str(tmp_path / "day"), "--quiet", "--no-plots"])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert "--deadline-s" in err and repr(value) in err
    assert not (tmp_path / "day").exists()


def test_a_measurement_with_the_wrong_number_of_legs_is_dropped_and_counted_not_fatal(smartds_case):
    """An agent's Measurement naming a known load with another leg count than the feeder's used to raise
    in ``prepare`` (zip strict), which ends the whole day; it is an unusable answer: counted, the profile stands."""
    from extods.operation.measure import encode_measurement

    cfg = smartds_case.config
    profiles = cfg.operation.profiles
    agent_first = profiles.model_copy(update={"precedence": ["agent", *[s for s in profiles.precedence
                                                                        if s != "agent"]]})
    config = cfg.model_copy(update={"operation": cfg.operation.model_copy(update={"profiles": agent_first})})
    case = dataclasses.replace(smartds_case, config=config)
    load = case.feeder.loads[0]
    owner = case.partition.bus_area[load.bus]
    legs = len(load.kw)
    plain = _day(case, periods=1).prepare(0)
    day = _day(case, periods=1)
    assert day.prepare(0, measured={owner: encode_measurement(load_kw={load.name: [1.0] * (legs + 1)})}) == plain
    assert day.bad_measurements[owner] == 1 == day.period_bad_measurements and day.measured_areas == 0
    day = _day(case, periods=1)  # right kW legs, wrong kvar legs: the kW is used, the kvar dropped and counted
    kvar_bad = encode_measurement(load_kw={load.name: [1.0] * legs}, load_kvar={load.name: [0.5] * (legs + 1)})
    assert day.prepare(0, measured={owner: kvar_bad}) != plain
    assert day.bad_measurements[owner] == 1 and day.measured_areas == 1
    day = _day(case, periods=1)  # the same load with the right legs is used
    assert day.prepare(0, measured={owner: encode_measurement(load_kw={load.name: [2.0] * legs})}) != plain
    assert sum(day.bad_measurements.values()) == 0 and day.measured_areas == 1


@pytest.mark.parametrize("field,value", [("t_start", "soon"), ("t_start", True), ("period_s", b"900"),
                                          ("period_s", "900")])
def test_decode_period_names_a_non_numeric_time_field(field, value):
    """t_start and period_s must be msgpack numbers: float() took "900", b"900" and True, and its own error
    ("could not convert string to float") named no field."""
    import msgpack

    body = msgpack.unpackb(encode_period(PeriodData(7, 1765650000.0, 900.0, [], [], [], [], [], [])))
    body[field] = value
    with pytest.raises(ValueError, match=f"period data {field} .* is not a number"):
        decode_period(msgpack.packb(body, use_bin_type=True))


def test_agent_machine_applies_a_period_that_arrived_while_the_previous_one_was_applied():
    """Period 2's data complete while period 1's is still being applied (state updating): it waited for
    the next finished solve, so the area stayed unready for period 2 until the coordinator's ready timeout."""
    from extods.protocol.events import UpdateArea
    from test_protocol import configured_agent

    agent = configured_agent()
    acts = agent.on_message(1.0, PeriodChunk(period=1, index=0, count=1, data=b"p1"))
    assert UpdateArea(1, b"p1") in acts and agent.state == "updating"
    acts = agent.on_message(1.1, PeriodChunk(period=2, index=0, count=1, data=b"p2"))
    assert [a.message for a in acts] == [PeriodAck(2, 1, ready=False)]
    acts = agent.area_updated(1.2, 1, ok=True)
    assert agent.period == 1 and UpdateArea(2, b"p2") in acts and agent.state == "updating"
    acts = agent.area_updated(1.3, 2, ok=True)
    assert acts[0].message == PeriodAck(2, 1, ready=True) and agent.period == 2


def test_the_csv_measurement_hook_follows_a_new_day_start(smartds_case, tmp_path):
    """The hook cached its profile source by feeder and period length only: asked for another day (a
    restarted coordinator with another --start), it kept reading the first day's rows of a dated CSV."""
    from extods.area.payload import subfeeder
    from extods.operation.measure import CsvMeasurement, decode_measurement

    area = subfeeder(smartds_case.feeder, smartds_case.specs[1])
    own = area.loads[0].name
    (tmp_path / "meter.csv").write_text(f"time,{own}\n2024-06-21T00:00,0.5\n2024-06-22T00:00,0.25\n",
                                        encoding="utf-8")
    hook = CsvMeasurement(tmp_path / "meter.csv")
    day1, day2 = 1718928000.0, 1718928000.0 + 86400.0  # 2024-06-21 and 2024-06-22, 00:00 UTC
    first = decode_measurement(hook(area, 0, day1, 900.0))["load_kw"][own]
    second = decode_measurement(hook(area, 0, day2, 900.0))["load_kw"][own]
    assert first == pytest.approx([0.5 * v for v in area.loads[0].kw])
    assert second == pytest.approx([0.25 * v for v in area.loads[0].kw])


@pytest.mark.parametrize("result", [None, 5, "load_kw"])
def test_agent_machine_answers_empty_when_the_measurement_hook_returns_no_bytes(result):
    """A hook returning something other than bytes: bytes(None) raised inside the agent (no answer, the
    coordinator waited its measure timeout every period), bytes(5) sent five zero bytes. Now: nothing measured."""
    from extods.wire.messages import Measurement, MeasureRequest
    from test_protocol import configured_agent

    agent = configured_agent()
    agent.on_message(1.0, MeasureRequest(period=0, t_start=1.7e9, period_s=900.0))
    acts = agent.measured(1.1, 0, result)
    assert [a.message for a in acts] == [Measurement(0, b"")] and agent.counters["measure_bad_result"] == 1


def test_agent_machine_hands_on_every_periods_setpoints_even_when_they_repeat():
    """In operation the setpoint hook is a field controller's refresh: once per period with the period's number,
    also when the setpoints (none, for an area without PV) are the previous period's; a FinalSetpoints the
    coordinator resends for a lost ack is only acknowledged."""
    from extods.protocol.events import ApplySetpoints, Send, UpdateArea
    from extods.wire.messages import Broadcast, FinalSetpoints, SetpointsAck
    from test_protocol import configured_agent

    agent = configured_agent()
    applied: list[ApplySetpoints] = []
    for period in range(3):
        acts = agent.on_message(1.0 + period, PeriodChunk(period=period, index=0, count=1, data=b"d"))
        assert any(isinstance(a, UpdateArea) for a in acts)
        agent.area_updated(1.1 + period, period, ok=True)
        agent.on_message(1.2 + period, Broadcast(iteration=period, tau=np.zeros(2), lam=np.zeros(2), t1=0.0))
        agent.solve_finished(1.3 + period, gamma=np.zeros(2), objective=0.0, status="Solved", t_lo_s=0.1)
        for copy in range(2):  # the second copy: the coordinator did not get our ack
            acts = agent.on_message(1.4 + period + 0.01 * copy, FinalSetpoints(converged=True, setpoints=()))
            assert [a.message for a in acts if isinstance(a, Send)] == [SetpointsAck(count=0)]
            applied += [a for a in acts if isinstance(a, ApplySetpoints)]
    assert applied == [ApplySetpoints(True, (), period=p) for p in range(3)]
    assert agent.counters["repeated_final"] == 3
    # a period that falls back before any iteration (hold: the same rows again) is still handed on
    agent.on_message(5.0, PeriodChunk(period=3, index=0, count=1, data=b"d"))
    acts = agent.on_message(5.1, FinalSetpoints(converged=False, setpoints=()))
    assert [a for a in acts if isinstance(a, ApplySetpoints)] == [ApplySetpoints(False, (), period=3)]


def _agent_first(case):
    cfg = case.config
    profiles = cfg.operation.profiles
    agent_first = profiles.model_copy(update={"precedence": ["agent", *[s for s in profiles.precedence
                                                                        if s != "agent"]]})
    config = cfg.model_copy(update={"operation": cfg.operation.model_copy(update={"profiles": agent_first})})
    return dataclasses.replace(case, config=config)


def test_a_measurement_naming_other_areas_loads_or_absurd_values_changes_nothing_but_bad_measurements(smartds_case):
    """Area 4 holds area 4's key only: other areas' loads x1.5, its own load at 1e300 kW or -1000 kW, a PV unit
    above its rating, an unknown name: all dropped and counted for area 4; the period's data is the profile's."""
    from extods.operation.measure import encode_measurement

    case = _agent_first(smartds_case)
    area_of = case.partition.bus_area
    theirs = [ld for ld in case.feeder.loads if area_of[ld.bus] != 4]
    own = next(ld for ld in case.feeder.loads if area_of[ld.bus] == 4)
    pv = case.feeder.pvs[0]
    plain = _day(case, periods=1).prepare(0)
    lies = [
        encode_measurement(load_kw={ld.name: [1.5 * x for x in ld.kw] for ld in theirs}),
        encode_measurement(load_kw={own.name: [1e300] * len(own.kw)}),
        encode_measurement(load_kw={own.name: [-1000.0] * len(own.kw)}),
        encode_measurement(load_kw={own.name: list(own.kw)}, load_kvar={own.name: [1e6] * len(own.kw)}),
        encode_measurement(pv_kw_available={pv.name: 2.0 * pv.kva_rating}),
        encode_measurement(load_kw={"no-such-load": [1.0]}),
        b"\x93junk",
    ]
    expected = [len(theirs), 1, 1, 1, 1, 1, 1]
    for lie, n in zip(lies, expected, strict=True):
        day = _day(case, periods=1)
        got = day.prepare(0, measured={4: lie})
        assert day.bad_measurements[4] == n == day.period_bad_measurements
        assert all(v == 0 for a, v in day.bad_measurements.items() if a != 4)
        if lie is not lies[3]:  # (that one's kW is area 4's own and in bounds: used, only its kvar dropped)
            assert got == plain and day.measured_areas == 0
    day = _day(case, periods=1)  # area 4's own load, in bounds, is used
    assert day.prepare(0, measured={4: encode_measurement(load_kw={own.name: [2 * x for x in own.kw]})}) != plain
    assert day.bad_measurements[4] == 0 and day.measured_areas == 1


def test_a_lying_area_leaves_the_day_as_it_was_and_the_day_goes_on(smartds_case, tmp_path, monkeypatch):
    """Every simulated agent measures with its local file; area 4's hook adds the other areas' loads x1.5 and
    its own at 1e300 kW (the day used to abort at period 0 with a traceback). The day runs, every period as
    the honest day's, and bad_measurements is written to periods.csv and operation_summary.json."""
    import msgpack

    from extods.operation import measure
    from extods.policy import make_policy
    from extods.results.operation import read_periods_csv
    from extods.runtime.sim_day import run_sim_day

    case = _agent_first(smartds_case)
    (tmp_path / "meters.csv").write_text("period,loads,pvs\n0,0.5,0.25\n1,0.6,0.5\n", encoding="utf-8")
    area_of = case.partition.bus_area
    theirs = {ld.name: [1.5 * x for x in ld.kw] for ld in case.feeder.loads if area_of[ld.bus] != 4}
    honest_hook = measure.CsvMeasurement
    assert theirs

    class Area4(honest_hook):
        """Area 4's meter of its first load is broken (no value: the profile stands); ``lie``: it says 1e300
        kW for it instead, and reports the other areas' loads x1.5."""

        lie = False

        def __call__(self, feeder, period, t_start_unix, period_s):
            data = super().__call__(feeder, period, t_start_unix, period_s)
            if not feeder.loads or any(area_of.get(ld.bus) != 4 for ld in feeder.loads):
                return data
            body = msgpack.unpackb(data)
            kw = body["load_kw"]
            first = next(iter(kw))
            if self.lie:
                kw[first] = [1e300] * len(kw[first])
                kw.update(theirs)
            else:
                del kw[first]
            return msgpack.packb(body, use_bin_type=True)

    class Lying(Area4):
        lie = True

    runs = {}
    for name, hook in (("honest", Area4), ("lying", Lying)):
        monkeypatch.setattr(measure, "CsvMeasurement", hook)
        day = _day(case, periods=2, agent_profile=tmp_path / "meters.csv", measure=True)
        summary = run_sim_day(case, make_policy("wait-all"), day, out_dir=tmp_path / name, plots=False)
        runs[name] = (summary, read_periods_csv(tmp_path / name / "periods.csv"))
    (honest, honest_rows), (lying, lying_rows) = runs["honest"], runs["lying"]
    assert honest["converged_periods"] == lying["converged_periods"] == 2
    assert honest["bad_measurements"] == {"1": 0, "2": 0, "3": 0, "4": 0}
    assert lying["bad_measurements"] == {"1": 0, "2": 0, "3": 0, "4": 2 * (len(theirs) + 1)}
    assert [r["bad_measurements"] for r in lying_rows] == [str(len(theirs) + 1)] * 2
    for h, w in zip(honest_rows, lying_rows, strict=True):
        assert h["iterations"] == w["iterations"] and h["objective"] == w["objective"]


def test_an_agent_killed_mid_period_is_named_in_missing_areas(smartds_case):
    """Area 3's agent applied the period's data and then goes silent mid-iteration (killed): the period falls
    back at its deadline and ``missing`` names it (it used to be empty: the area had been ready)."""
    from extods.protocol.phases import Phase
    from extods.sim.runner import COORDINATOR

    day = _day(smartds_case, ready_timeout_s=0.5)
    sim, machine = _sim_with(smartds_case, day)
    assert _period(sim, machine, day, 0, deadline_s=60.0).missing == ()
    session = machine.session
    sim.act(COORDINATOR, session.begin_period(sim.now, 1, day.prepare(1), deadline_s=5.0, warm=True))
    assert sim.run_until(lambda: machine.phase == Phase.ITERATING and machine.window.iterations >= 3)
    sim.endpoints[3].stopped = True
    assert sim.run_until(lambda: session.waiting_for_period)
    killed = session.outcomes[-1]
    assert killed.status == "deadline" and killed.ready_at is not None and killed.missing == (3,)


def test_period_rows_are_packed_and_read_back_unchanged():
    """PeriodRows keeps a --serve day's rows in about 0.2 KiB each (a PeriodRow object is about 1.6 KiB) and
    gives them back field for field, NaNs and odd start times included, without their strategies (the day adds
    those up as it goes: metrics.DayTotals)."""
    import tracemalloc

    from extods.operation.loop import PeriodRow, StrategyResult
    from extods.operation.period_rows import PeriodRows

    def row(i: int) -> PeriodRow:
        return PeriodRow(period=i, t_start="2024-06-21T00:15:00" if i % 3 else f"2024-06-21T00:00:0{i % 10}.25",
                         converged=bool(i % 2), iterations=40 + i, total_time_s=0.5 * i, objective=math.nan,
                         centralized_objective=0.1 * i, ac_v_min_pu=0.95, ac_v_max_pu=1.05, ac_nodes_outside=i % 4,
                         curtailed_kwh=1.5, fallback_used="hold" if i % 2 else "", status="deadline",
                         k_first=40 * i, missing_areas="2 3" if i % 5 == 0 else "", bad_measurements=i % 7,
                         strategies={n: StrategyResult(0.9, 1.1, i % 3, 0.2, math.nan, 3.0, bool(i % 2))
                                     for n in ("no-control", "volt-var", "dopf")[: i % 4]})

    for memory_rows in (0, 7):  # all in memory; the newest fewer than 7 in memory, the rest in the spill file
        rows = PeriodRows(PeriodRow, StrategyResult, memory_rows=memory_rows)
        for i in range(50):
            rows.append(row(i))
        assert len(rows) == 50 and [r.period for r in rows[-3:]] == [47, 48, 49] and rows[-1].period == 49
        assert rows[3].period == 3 and [r.period for r in rows[40:43]] == [40, 41, 42]
        for i, got in enumerate(rows):
            assert repr(dataclasses.asdict(got)) == repr(dataclasses.asdict(dataclasses.replace(row(i), strategies={})))
    packed, spilled = PeriodRows(PeriodRow, StrategyResult, memory_rows=0), PeriodRows(PeriodRow, StrategyResult)
    traced = {}
    tracemalloc.start()
    for rows in (packed, spilled):
        before = tracemalloc.get_traced_memory()[0]
        for i in range(1000):  # start times that round-trip as Unix seconds (an odd one is kept as text)
            rows.append(dataclasses.replace(row(i), t_start="2024-06-21T00:15:00"))
        traced[rows] = tracemalloc.get_traced_memory()[0] - before
    tracemalloc.stop()
    assert traced[packed] / 1000 < 512  # in memory: about 0.2 KiB a row
    assert traced[spilled] < 64 * 512  # spilled: at most the newest 64 rows are held, whatever the day's length
    assert [r.period for r in spilled][995:] == [995, 996, 997, 998, 999]
