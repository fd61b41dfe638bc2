"""The live runtime end to end: real processes, real UDP on 127.0.0.1, the repository's IEEE 123 case in 3 areas.

Also the helpers the other tests/test_live_*.py files use (case and impairment files in tmp_path,
starting the commands as processes with a hard timeout each).
"""

from __future__ import annotations

import csv
import functools
import json
import math
import os
import stat
import subprocess
import sys
import time
import tomllib
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import pytest

from extods.net.launch import ChildProcess, agent_command, spawn

REPO = Path(__file__).resolve().parents[1]
BASE_CONFIG = REPO / "configs" / "ieee123_5area.toml"
AREAS = 3
RUN_TIMEOUT_S = 120.0  # a hard cap per command: a hang fails the test instead of blocking the suite

pytestmark = pytest.mark.slow


# -- files -----------------------------------------------------------------------------------------
def _toml_key(key: object) -> str:
    text = str(key)
    return text if text.replace("_", "").replace("-", "").isalnum() else json.dumps(text)


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{ " + ", ".join(f"{_toml_key(k)} = {_toml_value(v)}" for k, v in value.items()) + " }"
    raise TypeError(f"cannot write {value!r} as TOML")


def dump_toml(data: dict[str, Any]) -> str:
    """Enough TOML for a case config: scalars, tables of scalars, arrays of tables."""
    head, tables, arrays = [], [], []
    for key, value in data.items():
        if isinstance(value, dict):
            tables.append(f"[{key}]\n" + "".join(f"{_toml_key(k)} = {_toml_value(v)}\n" for k, v in value.items()))
        elif isinstance(value, list) and value and all(isinstance(v, dict) for v in value):
            arrays += [f"[[{key}]]\n" + "".join(f"{_toml_key(k)} = {_toml_value(v)}\n" for k, v in row.items())
                       for row in value]
        else:
            head.append(f"{_toml_key(key)} = {_toml_value(value)}\n")
    return "".join(head) + "\n" + "\n".join(tables + arrays)


def write_case(tmp_path: Path, *, areas: int = AREAS, max_iter: int | None = None,
               register_timeout_s: float | None = None, name: str = "case.toml") -> Path:
    """The repository's default case, in ``areas`` areas, as a config in tmp_path."""
    data = tomllib.loads(BASE_CONFIG.read_text(encoding="utf-8"))
    data["feeder"] = str((BASE_CONFIG.parent / data["feeder"]).resolve())
    data.setdefault("partition", {})["areas"] = areas
    if max_iter is not None:
        data.setdefault("admm", {})["max_iter"] = max_iter
    net = data.setdefault("network", {})
    net["port"] = 0
    if register_timeout_s is not None:
        net["register_timeout_s"] = register_timeout_s
    path = tmp_path / name
    path.write_text(dump_toml(data), encoding="utf-8")
    return path


def write_impairment(tmp_path: Path, text: str, name: str = "impairment.toml") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def read_csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


def count_rows(path: Path) -> int:
    try:
        with open(path, encoding="utf-8") as f:
            return max(0, sum(1 for _ in f) - 1)
    except FileNotFoundError:
        return 0


def summary_of(out: Path) -> dict[str, Any]:
    return json.loads((out / "summary.json").read_text(encoding="utf-8"))


# -- processes -------------------------------------------------------------------------------------
def extods(*args: str) -> list[str]:
    # not ``-m extods.cli.main``: that would load the module twice (as __main__ and by name)
    return [sys.executable, "-c", "import sys; from extods.cli.main import main; sys.exit(main())", *args]


def coordinator_cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "extods.cli.coordinator", *args]


def run_cmd(cmd: Sequence[str], timeout_s: float = RUN_TIMEOUT_S) -> subprocess.CompletedProcess[str]:
    """Run to the end (a timeout kills it and fails the test)."""
    try:
        return subprocess.run(list(cmd), capture_output=True, text=True, timeout=timeout_s, check=False,
                              start_new_session=True)
    except subprocess.TimeoutExpired as exc:
        pytest.fail(f"{' '.join(cmd[2:5])} ... did not end within {timeout_s} s; output: {exc.stdout!r}")


def wait_for(predicate, timeout_s: float, what: str, *, children: Sequence[ChildProcess] = ()) -> None:
    """Poll ``predicate`` until true; fail (showing the children's logs) after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(0.05)
    logs = "\n".join(f"--- {c.name}:\n{c.log_text()[-3000:]}" for c in children)
    pytest.fail(f"timed out after {timeout_s} s waiting for {what}\n{logs}")


def listening_port(child: ChildProcess, timeout_s: float = 60.0) -> int:
    """The UDP port a coordinator (or ``extods run``) printed once it was bound."""
    found: list[int] = []

    def printed() -> bool:
        for line in child.log_text().splitlines():
            for marker in ("listening on udp ", "coordinator on udp "):
                if marker in line:
                    found.append(int(line.split(marker, 1)[1].split(";")[0].rsplit(":", 1)[1]))
                    return True
        if child.poll() is not None:
            pytest.fail(f"{child.name} ended with {child.returncode} before listening:\n{child.log_text()}")
        return False

    wait_for(printed, timeout_s, f"{child.name} to listen", children=[child])
    return found[0]


class Live:
    """A coordinator process plus agent processes started by a test; ``close`` stops whatever is left."""

    def __init__(self, tmp_path: Path) -> None:
        self.tmp = tmp_path
        self.children: list[ChildProcess] = []
        self.agents: dict[int, ChildProcess] = {}
        self.keys = tmp_path / "keys"

    def make_keys(self, config: Path) -> None:
        """``extods keys`` run in this process (the command's own tests start it as a process): a live run's
        keys, without one more interpreter start-up per test."""
        from extods.cli.main import main

        assert main(["keys", "--config", str(config), "--out", str(self.keys)]) == 0

    def coordinator(self, config: Path, out: Path, *args: str, port: int = 0, name: str = "coordinator"
                    ) -> tuple[ChildProcess, int]:
        cmd = coordinator_cmd("--config", str(config), "--key-dir", str(self.keys), "--out", str(out),
                              "--port", str(port), *args)
        child = spawn(cmd, name=name, log_path=self.tmp / f"{name}.log")
        self.children.append(child)
        return child, listening_port(child)

    def agent(self, area: int, port: int, *extra: str, impairment: Path | None = None, stay: bool = False,
              silence_s: float | None = None, tag: str = "") -> ChildProcess:
        cmd = agent_command(area, f"127.0.0.1:{port}", self.keys / f"area-{area}.key", impairment=impairment,
                            stay=stay, seed=area, silence_s=silence_s, hello_interval_s=0.3)
        name = f"agent-{area}{tag}"
        child = spawn([*cmd, *extra], name=name, log_path=self.tmp / f"{name}.log")
        self.children.append(child)
        self.agents[area] = child
        return child

    def close(self) -> None:
        for child in self.children:
            child.stop(grace_s=2.0)


@pytest.fixture
def live(tmp_path: Path):
    handle = Live(tmp_path)
    yield handle
    handle.close()


def sim_reference(config: Path, policy: str = "wait-all") -> dict[str, Any]:
    """The virtual-time run of the same case (``extods sim``'s engine, in this process)."""
    return _sim_reference(config.read_text(encoding="utf-8"), policy)


@functools.lru_cache(maxsize=8)
def _sim_reference(text: str, policy: str) -> dict[str, Any]:  # keyed by the config's text (paths are absolute)
    import tempfile

    from extods.case.config import load_config
    from extods.case.prepared import prepare_case
    from extods.policy import make_policy, parse_policy_spec
    from extods.sim.runner import Simulation

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "case.toml"
        path.write_text(text, encoding="utf-8")
        case = prepare_case(load_config(path))
    name, params = parse_policy_spec(policy)
    return Simulation(case, make_policy(name, **params)).run()


# -- tests -----------------------------------------------------------------------------------------
def test_run_wait_all_matches_the_simulator(tmp_path: Path) -> None:
    config = write_case(tmp_path)
    out = tmp_path / "run"
    res = run_cmd(extods("run", "--config", str(config), "--policy", "wait-all", "--out", str(out), "--quiet"))
    assert res.returncode == 0, res.stdout + res.stderr
    live_summary = summary_of(out)
    sim = sim_reference(config)
    assert live_summary["mode"] == "live" and live_summary["converged"] and sim["converged"]
    assert live_summary["iterations"] == sim["iterations"]
    assert math.isclose(live_summary["objective"], sim["objective"], rel_tol=1e-6)
    # every file extods sim writes, with one row per iteration and one per area and iteration
    assert count_rows(out / "iterations.csv") == sim["iterations"]
    assert count_rows(out / "area_iterations.csv") == AREAS * sim["iterations"]
    rows = read_csv(out / "setpoints.csv")
    assert rows and {r["pv"] for r in rows} <= {f"pv{i:02d}" for i in range(1, 21)}
    # the agents got the same setpoints and left after the Shutdown
    for a in range(1, AREAS + 1):
        log = (out / "logs" / f"agent-{a}.log").read_text()
        assert "registered with 127.0.0.1:" in log and "exiting (shutdown: converged)" in log
    agent_rows = [r for a in range(1, AREAS + 1) for r in read_csv(out / "agents" / f"area-{a}-setpoints.csv")]
    assert sorted((r["pv"], r["phase"], r["p_kw"]) for r in agent_rows) == sorted(
        (r["pv"], r["phase"], r["p_kw"]) for r in rows)
    assert all(r["converged"] == "1" for r in agent_rows)
    assert live_summary["drops"] == {}
    assert {str(a) for a in range(AREAS + 1)} <= set(live_summary["packet_bytes"])
    assert (out / "keys" / "area-1.key").exists()
    # every agent's peak RSS and start-up time, and the coordinator's peak RSS, from the agents' own reports
    assert set(live_summary["agent_peak_rss_mib"]) == {str(a) for a in range(1, AREAS + 1)}
    assert all(10 < v < 4096 for v in live_summary["agent_peak_rss_mib"].values())
    assert set(live_summary["agent_startup_s"]) == {str(a) for a in range(1, AREAS + 1)}
    assert all(v > 0 for v in live_summary["agent_startup_s"].values())
    assert live_summary["coordinator_peak_rss_mib"] > 10


def test_registration_timeout_names_the_missing_area(tmp_path: Path, live: Live) -> None:
    # long enough for two agent processes to start and register on a loaded machine (at 3 s, area 1 once
    # missed it at load 14 and the message named areas 1 and 3); area 3 never comes either way
    config = write_case(tmp_path, register_timeout_s=12.0)
    live.make_keys(config)
    coordinator, port = live.coordinator(config, tmp_path / "out")
    agents = [live.agent(a, port) for a in (1, 2)]
    assert coordinator.wait(RUN_TIMEOUT_S) == 1
    text = coordinator.log_text()
    assert "registration_timeout" in text and "area(s) 3" in text
    assert "Traceback" not in text
    # the registered agents were told to leave
    for agent in agents:
        assert agent.wait(20.0) == 0, agent.log_text()
        assert "shutdown: registration_timeout" in agent.log_text()
    assert summary_of(tmp_path / "out")["status"] == "registration_timeout"


def test_usage_and_config_errors_exit_2(tmp_path: Path) -> None:
    config = write_case(tmp_path)
    bad = tmp_path / "bad.toml"
    bad.write_text(config.read_text().replace("rho = 50.0", "rho = -1.0"))
    res = run_cmd(coordinator_cmd("--config", str(bad), "--key-dir", str(tmp_path)), 60)
    assert res.returncode == 2 and "rho" in res.stderr and "Traceback" not in res.stderr
    res = run_cmd(coordinator_cmd("--config", str(config), "--key-dir", str(tmp_path / "nokeys")), 60)
    assert res.returncode == 2 and "area-1.key" in res.stderr and "Traceback" not in res.stderr
    res = run_cmd(extods("run", "--config", str(config), "--policy", "nonsense", "--out", str(tmp_path / "o")), 60)
    assert res.returncode == 2 and "Traceback" not in res.stderr
    # the agent: a missing key file, a bad address
    res = run_cmd([sys.executable, "-m", "extods.cli.agent", "--area", "1", "--coordinator", "127.0.0.1:9",
                   "--key-file", str(tmp_path / "missing.key")], 30)
    assert res.returncode == 2 and "missing.key" in res.stderr and "Traceback" not in res.stderr
    res = run_cmd([sys.executable, "-m", "extods.cli.agent", "--area", "1", "--coordinator", "localhost",
                   "--key-file", str(tmp_path / "missing.key")], 30)
    assert res.returncode == 2 and "HOST:PORT" in res.stderr


def test_keys_command_writes_private_key_files(tmp_path: Path) -> None:
    from extods.wire.keys import load_key

    config = write_case(tmp_path)
    out = tmp_path / "keys"
    res = run_cmd(extods("keys", "--config", str(config), "--out", str(out)), 60)
    assert res.returncode == 0, res.stderr
    files = sorted(p.name for p in out.iterdir())
    assert files == [f"area-{a}.key" for a in range(1, AREAS + 1)]
    keys = {load_key(out / f) for f in files}
    assert len(keys) == AREAS  # all different
    assert all(stat.S_IMODE(os.stat(out / f).st_mode) == 0o600 for f in files)
    # refusing to overwrite keys that may already be deployed
    res = run_cmd(extods("keys", "--config", str(config), "--out", str(out)), 60)
    assert res.returncode == 2 and "--force" in res.stderr


LIGHT_CHECK = r"""
import sys
import numpy as np
import extods.cli.agent
from extods.cli.agent import agent_from_args, build_parser
from extods.net.loop import run
from extods.area.worker import AreaWorker
args = build_parser().parse_args(["--area", "1", "--coordinator", "127.0.0.1:9", "--key-file", sys.argv[1],
                                  "--impairment", sys.argv[3]])
agent = agent_from_args(args)
worker = AreaWorker()
assert worker.build(open(sys.argv[2], "rb").read()) is None
n = len(worker.config.payload.shared_keys)
out = worker.solve(np.ones(n), np.zeros(n))
assert out.solution.ok, out.solution.status
heavy = sorted(m for m in ("opendssdirect", "sklearn", "matplotlib", "cvxpy", "networkx") if m in sys.modules)
print("HEAVY", heavy)
"""


def test_agent_import_path_is_light(tmp_path: Path) -> None:
    from extods.case.config import load_config
    from extods.case.prepared import prepare_case
    from extods.wire.keys import make_key, save_key

    case = prepare_case(load_config(write_case(tmp_path)))
    (tmp_path / "payload.bin").write_bytes(case.payloads[1])
    save_key(tmp_path / "k.key", make_key())
    imp = write_impairment(tmp_path, '[defaults]\ncompute = { dist = "constant", value_s = 0.01 }\n')
    res = run_cmd([sys.executable, "-c", LIGHT_CHECK, str(tmp_path / "k.key"), str(tmp_path / "payload.bin"),
                   str(imp)], 60)
    assert res.returncode == 0, res.stderr
    assert "HEAVY []" in res.stdout, res.stdout
