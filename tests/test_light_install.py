"""The light agent install: the base package in a fresh virtual environment, without the server side.

``pip install extods`` (no extra) must give a working ``extods-agent``: its real base dependencies
(numpy, scipy, clarabel, msgpack, pydantic) and nothing of ``extods[server]`` (cvxpy, scikit-learn,
networkx, OpenDSSDirect.py, matplotlib, rich). The environment has no access to the packages of this one
(no --system-site-packages), so an agent that imported any server library would fail here. The
agent from that environment then takes part in a real run with a coordinator from this one.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from test_live import AREAS, REPO, RUN_TIMEOUT_S, Live, live, summary_of, write_case

pytestmark = pytest.mark.slow
__all__ = ["live"]  # the fixture, shared with test_live.py

SERVER_MODULES = ("cvxpy", "sklearn", "networkx", "opendssdirect", "matplotlib", "rich")
BASE_MODULES = ("numpy", "scipy", "clarabel", "msgpack", "pydantic")


def _clean_env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV")}
    env["PYTHONNOUSERSITE"] = "1"
    return env


def _run(cmd: list[str], timeout_s: float = 300) -> subprocess.CompletedProcess[str]:
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s, check=False, env=_clean_env())


@pytest.fixture(scope="module")
def light_venv(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A fresh venv with ``pip install <this project>`` (base dependencies only), built from a copy of the tree."""
    root = tmp_path_factory.mktemp("light")
    project = root / "project"
    project.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(REPO / name, project / name)
    shutil.copytree(REPO / "src", project / "src",
                    ignore=shutil.ignore_patterns("__pycache__", "*.egg-info", "*.pyc"))
    venv = root / "venv"
    res = _run([sys.executable, "-m", "venv", str(venv)], 120)
    assert res.returncode == 0, res.stderr
    res = _run([str(venv / "bin" / "python"), "-m", "pip", "install", "-q", "--no-compile",
                "--disable-pip-version-check", str(project)], 600)
    assert res.returncode == 0, f"pip install of the base package failed:\n{res.stdout}\n{res.stderr}"
    return venv


def test_base_install_has_the_agent_and_not_the_server_side(light_venv: Path) -> None:
    python = str(light_venv / "bin" / "python")
    probe = ("import importlib.util, sys; "
             "print(' '.join(m for m in sys.argv[1:] if importlib.util.find_spec(m) is None))")
    res = _run([python, "-c", probe, *SERVER_MODULES, *BASE_MODULES])
    assert res.returncode == 0, res.stderr
    assert res.stdout.split() == list(SERVER_MODULES)  # every server library missing, every base one there
    res = _run([str(light_venv / "bin" / "extods-agent"), "--help"])
    assert res.returncode == 0 and "--coordinator" in res.stdout, res.stderr
    res = _run([str(light_venv / "bin" / "extods"), "--help"])  # the umbrella command still lists everything
    assert res.returncode == 0 and "keys" in res.stdout, res.stderr


def test_server_commands_in_a_base_install_say_what_to_install(light_venv: Path, tmp_path: Path) -> None:
    config = write_case(tmp_path)
    extods = str(light_venv / "bin" / "extods")
    for cmd in ([extods, "sim", "--config", str(config), "--out", str(tmp_path / "s")],
                [extods, "centralized", "--config", str(config), "--out", str(tmp_path / "c")],
                [extods, "import-dss", str(tmp_path / "missing.dss"), "-o", str(tmp_path / "f.json")],
                [extods, "sweep", "--config", str(config), "--thresholds", "0.1", "--reps", "1", "--out",
                 str(tmp_path / "w")],
                [str(light_venv / "bin" / "extods-coordinator"), "--config", str(config), "--key-dir", str(tmp_path)]):
        res = _run(cmd)
        lines = res.stderr.strip().splitlines()
        assert res.returncode == 2 and len(lines) == 1, (cmd[1], res.stderr)
        assert "install extods[server]" in lines[0], lines[0]


def test_an_agent_of_the_base_install_takes_part_in_a_run(light_venv: Path, tmp_path: Path, live: Live) -> None:
    from extods.net.launch import agent_command, spawn

    config = write_case(tmp_path)
    live.make_keys(config)
    out = tmp_path / "out"
    coordinator, port = live.coordinator(config, out, "--policy", "wait-all")
    light = agent_command(1, f"127.0.0.1:{port}", live.keys / "area-1.key", hello_interval_s=0.3,
                          python=str(light_venv / "bin" / "python"))
    child = spawn(light, name="agent-1-light", log_path=tmp_path / "agent-1-light.log", env=_clean_env())
    live.children.append(child)
    for a in range(2, AREAS + 1):
        live.agent(a, port)
    assert coordinator.wait(RUN_TIMEOUT_S) == 0, coordinator.log_text()
    assert summary_of(out)["converged"]
    assert child.wait(20) == 0, child.log_text()
    text = child.log_text()
    assert "registered with" in text and "exiting (shutdown: converged)" in text, text
