"""One builder of the coordinator machine for the simulator and the live runtime (extods.case.builder)."""

import dataclasses

from extods.case.builder import MachinePreset, build_coordinator, live_preset, sim_preset
from extods.case.config import load_config
from extods.case.prepared import prepare_case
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
    live = build_coordinator(case, make_policy("wait-all"), live_preset(case))
    assert live.settings.register_timeout_s == 7.5
    assert sim.settings.register_timeout_s == CoordinatorSettings().register_timeout_s
    assert dataclasses.replace(live.settings, register_timeout_s=sim.settings.register_timeout_s) == sim.settings
    assert sim.missing_areas() == live.missing_areas() == sorted(case.payloads)

    clock = iter([0.0, 0.25]).__next__
    preset = MachinePreset("test", config_id_base=1000, register_timeout_s=2.0, perf_counter=clock)
    built = build_coordinator(case, make_policy("wait-all"), preset)
    assert built.settings.register_timeout_s == 2.0 and built.settings.epsilon == case.config.admm.epsilon
    given = CoordinatorSettings(register_timeout_s=3.0)
    assert build_coordinator(case, make_policy("wait-all"), preset, settings=given).settings is given
    assert live_preset(case).config_id_base != live_preset(case).config_id_base  # random: never a stale config id
    assert sim_preset().config_id_base == 1 and sim_preset().register_timeout_s is None
    fixed = sim_preset(0.25).perf_counter
    assert [fixed(), fixed(), fixed(), fixed()] == [0.0, 0.25, 0.0, 0.25]


def test_simulation_drives_the_machine_it_is_given(tmp_path):
    """The simulator builds no machine of its own when given one, and refuses machine settings beside it."""
    import pytest

    from extods.protocol.operation import PeriodSession

    case = prepare_case(load_config(DEFAULT))
    machine = build_coordinator(case, make_policy("wait-all"), sim_preset(0.001), session=PeriodSession())
    sim = Simulation(case, machine=machine)
    assert sim.coordinator is machine and sim.policy is machine.policy
    sim.start_machines()
    assert sim.run_until(lambda: machine.session.waiting_for_period)
    assert machine.phase == "between" and machine.k == -1  # registered; no solve until the driver begins a period
    with pytest.raises(ValueError):
        Simulation(case, machine=machine, tcc_s=0.001)


def test_the_asyncio_adapter_loads_no_whole_run_code():
    """``extods.net.coordinator`` is only the adapter: importing it in a fresh interpreter loads nothing of the
    whole runs (runtime/), the summaries or the command line."""
    import json
    import subprocess
    import sys

    code = ("import json, sys\nimport extods.net.coordinator\n"
            "print(json.dumps(sorted(m for m in sys.modules if m.startswith('extods.'))))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    loaded = json.loads(out.stdout.strip().splitlines()[-1])
    assert "extods.net.coordinator" in loaded
    assert [m for m in loaded if m.startswith(("extods.runtime", "extods.cli", "extods.results.summary"))] == []


def test_architecture_md_names_every_package_and_only_files_that_exist():
    import re
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent
    text = (root / "docs" / "architecture.md").read_text(encoding="utf-8")
    packages = sorted(p.name for p in (root / "src" / "extods").iterdir() if (p / "__init__.py").is_file())
    assert packages and [p for p in packages if f"`{p}/`" not in text] == []
    files = set(re.findall(r"`((?:[a-z_]+/)+[a-z_]+\.(?:py|md))`", text))
    assert "protocol/phases.py" in files and "runtime/day.py" in files
    missing = [f for f in files if not any((base / f).is_file() for base in (root / "src" / "extods", root))]
    assert missing == []
