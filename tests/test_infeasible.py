"""Infeasible cases said plainly (issue 19 item 5): status ``infeasible``, one line naming the limit, exit 1,
before iterating; an agent whose area problem has no feasible point reports it (no registration_timeout);
an infeasible operating period gets the fallback and the day goes on."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from extods.area.payload import build_payload
from extods.case.config import load_config
from extods.case.prepared import prepare_case
from extods.model.qp import VoltageLimits
from extods.policy import make_policy
from extods.sim.runner import Simulation

ROOT = Path(__file__).resolve().parents[1]
IEEE13 = ROOT / "feeders" / "ieee13.json"


def _ieee13_config(tmp_path: Path, v_max: float, extra: str = "") -> Path:
    path = tmp_path / f"ieee13_{v_max:g}.toml"
    path.write_text(f'name = "ieee13"\nfeeder = "{IEEE13}"\n[opf]\nv_max_pu = {v_max}\n[partition]\nareas = 3\n'
                    + extra, encoding="utf-8")
    return path


def test_ieee13_at_v_max_1_05_ends_infeasible_before_iterating_naming_the_regulator_bus(tmp_path, capsys):
    from extods.cli.main import main

    out = tmp_path / "sim"
    assert main(["sim", "--feeder", str(IEEE13), "--areas", "3", "--out", str(out), "--quiet"]) == 1
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "infeasible" and summary["iterations"] == 0 and not summary["converged"]
    message = summary["message"]
    assert "\n" not in message
    assert message.startswith("ieee13: regulator bus rg60 phase ")
    assert "above v_max 1.05" in message and "no controllable unit in reach" in message
    detail = summary["infeasibility"]
    assert detail["bus"] == "rg60" and detail["side"] == "above" and detail["units_in_reach"] == []
    assert 1.05 < detail["v_pu"] < 1.06
    assert sorted(p.name for p in out.iterdir()) == ["summary.json"]  # no header-only CSV posing as a result
    assert "infeasible: ieee13: regulator bus rg60" in capsys.readouterr().out


def test_ieee13_at_the_v_max_its_docs_give_converges():
    """configs/ieee13_3area.toml is the feeder of the infeasible case above at the v_max its docs give."""
    cfg = load_config(ROOT / "configs" / "ieee13_3area.toml")
    assert cfg.feeder_path.resolve() == IEEE13 and cfg.partition.areas == 3 and cfg.opf.v_max_pu == 1.06
    summary = Simulation(prepare_case(cfg), make_policy("wait-all")).run()
    assert summary["status"] == "converged"
    assert summary["objective_gap_rel"] == pytest.approx(0.0, abs=1e-4)


def test_the_diagnosis_names_the_units_in_reach_when_they_cannot_hold_a_limit():
    """IEEE 123 with v_max 1.0: the band's top is below what the regulated trunk sits at, but the case's PV
    units do move those nodes (the linear model's sensitivities), only not far enough."""
    from extods.model.feasibility import diagnose

    feeder = load_config(ROOT / "configs" / "ieee123_5area.toml").load_case_feeder()
    found = diagnose(feeder, VoltageLimits(0.95, 1.0))
    assert found is not None and found.side == "above" and found.v_pu > 1.0
    assert found.units_in_reach  # some units move it
    assert "cannot hold it at their limits" in found.message
    assert diagnose(feeder, VoltageLimits(0.95, 1.05)) is None  # the default band: nothing to relax


def test_an_agent_whose_area_problem_has_no_feasible_point_ends_the_run_infeasible_naming_its_area(tmp_path):
    """The case is feasible (v_max 1.06), but area 2's configuration carries a band its own buses cannot
    meet (1.0 .. 1.02 pu): its first solve proves infeasibility; the agent says so instead of registering
    again for ever, and the coordinator ends the run (no registration_timeout, no iteration)."""
    cfg = load_config(_ieee13_config(tmp_path, 1.06))
    case = prepare_case(cfg)
    case.payloads[2] = build_payload(case.feeder, case.specs[2], rho=cfg.admm.payload_rho,
                                     limits=VoltageLimits(1.0, 1.02), pv_phases=case.pv_phases[2])
    sim = Simulation(case, make_policy("wait-all"))
    summary = sim.run()
    assert summary["status"] == "infeasible" and summary["iterations"] == 0
    assert summary["message"].startswith("area 2: the area problem has no feasible point (solver status ")
    assert sim.agents[2].counters["build_infeasible"] >= 1
    assert sim.agents[2].counters["build_failed"] == 0


def test_an_infeasible_period_gets_the_fallback_and_the_day_goes_on(tmp_path):
    """IEEE 13 at v_max 1.06 with the load at 2.5 x in the middle period: that period's low voltages cannot
    be held (no PV units at all): it is infeasible, held at the last converged setpoints; the next converges."""
    from extods.cli.main import main
    from extods.results.operation import read_periods_csv

    (tmp_path / "day.csv").write_text("time,loads,pvs\n2024-06-21T00:00:00,1.0,0\n2024-06-21T00:15:00,2.5,0\n"
                                      "2024-06-21T00:30:00,1.0,0\n", encoding="utf-8")
    extra = ('[operation]\nperiod = "15min"\nstart = 2024-06-21T00:00:00\nperiods = 3\nfallback = "hold"\n'
             '[operation.profiles]\nprecedence = ["csv"]\ncsv = "day.csv"\n')
    out = tmp_path / "day"
    assert main(["operate", "--config", str(_ieee13_config(tmp_path, 1.06, extra)), "--out", str(out),
                 "--quiet", "--no-plots"]) == 0
    rows = read_periods_csv(out / "periods.csv")
    assert [r["status"] for r in rows] == ["converged", "infeasible", "converged"]
    assert rows[1]["converged"] == "0" and rows[1]["iterations"] == "0" and rows[1]["fallback_used"] == "hold"
    summary = json.loads((out / "operation_summary.json").read_text())
    [entry] = summary["infeasible_periods"]
    assert entry["period"] == 1 and "below v_min 0.95" in entry["message"]


def test_a_live_run_of_an_infeasible_case_ends_before_any_agent_starts(tmp_path, capsys):
    from extods.cli.main import main

    out = tmp_path / "live"
    assert main(["run", "--feeder", str(IEEE13), "--areas", "3", "--out", str(out), "--quiet", "--no-plots"]) == 1
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "infeasible" and summary["mode"] == "live"
    assert "rg60" in summary["message"]
    assert not (out / "logs").exists()  # no agent process was started
    assert "extods run: infeasible: ieee13: regulator bus rg60" in capsys.readouterr().err


def test_live_an_agent_process_with_an_infeasible_area_problem_ends_the_run_infeasible(tmp_path):
    """The same as in the simulator, over UDP on loopback with real agent processes: the coordinator ends
    with status infeasible naming area 2 (long before its registration timeout), and area 2's agent is told
    to leave (an agent that had not registered yet by then keeps calling a coordinator that is gone)."""
    import asyncio

    from extods.net.keys import key_path, write_area_keys
    from extods.net.launch import agent_command, spawn
    from extods.runtime.live_run import run_coordinator

    cfg = load_config(_ieee13_config(tmp_path, 1.06, '[network]\nregister_timeout_s = 600.0\n'))
    case = prepare_case(cfg)
    case.payloads[2] = build_payload(case.feeder, case.specs[2], rho=cfg.admm.payload_rho,
                                     limits=VoltageLimits(1.0, 1.02), pv_phases=case.pv_phases[2])
    keys = write_area_keys(tmp_path / "keys", sorted(case.payloads))
    children = []

    def start_agents(node) -> None:
        host, port = node.address
        for a in sorted(case.payloads):
            cmd = agent_command(a, f"{host}:{port}", key_path(tmp_path / "keys", a), hello_interval_s=0.3)
            children.append(spawn(cmd, name=f"agent-{a}", log_path=tmp_path / f"agent-{a}.log"))

    try:
        summary = asyncio.run(run_coordinator(case, make_policy("wait-all"), keys, out_dir=tmp_path / "out",
                                              on_listening=start_agents, max_wall_s=300.0))
        assert summary["status"] == "infeasible" and summary["iterations"] == 0
        assert summary["message"].startswith("area 2: the area problem has no feasible point")
        agent2 = children[1]
        assert agent2.wait(60.0) == 0, agent2.log_text()
        text = agent2.log_text()
        assert "no feasible point" in text and "shutdown: infeasible" in text
    finally:
        for child in children:
            child.stop(grace_s=2.0)


def test_the_coordinator_ends_only_on_an_agents_infeasible_shutdown_while_registering(tmp_path):
    from extods.case.builder import build_coordinator, sim_preset
    from extods.protocol.phases import Phase
    from extods.wire.messages import Shutdown

    case = prepare_case(load_config(_ieee13_config(tmp_path, 1.06)))
    machine = build_coordinator(case, make_policy("wait-all"), sim_preset(None))
    machine.start(0.0)
    assert machine.on_message(0.1, 1, Shutdown(reason="leaving")) == []  # counted, ignored
    assert machine.counters["agent_shutdown"] == 1 and machine.phase == Phase.REGISTERING
    actions = machine.on_message(0.2, 3, Shutdown(reason="infeasible: its band cannot be met"))
    assert machine.phase == Phase.DONE
    assert machine.outcome is not None and machine.outcome.status == "infeasible"
    assert machine.outcome.message == "area 3: its band cannot be met"
    assert any(isinstance(getattr(a, "message", None), Shutdown) for a in actions)  # every agent told
