"""One builder of the coordinator machine for the simulator and the live runtime (extods.case.builder)."""

import dataclasses

from extods.case.builder import build_coordinator
from extods.case.config import load_config
from extods.case.prepared import prepare_case
from extods.net.coordinator import make_machine
from extods.policy import make_policy
from extods.protocol.coordinator import CoordinatorSettings
from extods.sim.runner import Simulation
from test_sim import DEFAULT


def test_sim_and_live_machines_differ_only_in_what_the_builder_takes_explicitly(tmp_path):
    text = DEFAULT.read_text(encoding="utf-8").replace('"../feeders/', f'"{DEFAULT.parent.parent / "feeders"}/')
    config = tmp_path / "case.toml"
    assert "register_timeout_s = 60.0" in text
    config.write_text(text.replace("register_timeout_s = 60.0", "register_timeout_s = 7.5"), encoding="utf-8")
    case = prepare_case(load_config(config))
    sim = Simulation(case, make_policy("wait-all")).coordinator
    live = make_machine(case, make_policy("wait-all"))
    assert live.settings.register_timeout_s == 7.5
    assert sim.settings.register_timeout_s == CoordinatorSettings().register_timeout_s
    assert dataclasses.replace(live.settings, register_timeout_s=sim.settings.register_timeout_s) == sim.settings
    assert sim.missing_areas() == live.missing_areas() == sorted(case.payloads)

    clock = iter([0.0, 0.25]).__next__
    built = build_coordinator(case, make_policy("wait-all"), config_id_base=1000, register_timeout_s=2.0,
                              perf_counter=clock)
    assert built.settings.register_timeout_s == 2.0 and built.settings.epsilon == case.config.admm.epsilon
    given = CoordinatorSettings(register_timeout_s=3.0)
    assert build_coordinator(case, make_policy("wait-all"), config_id_base=1, register_timeout_s=2.0,
                             perf_counter=clock, settings=given).settings is given
