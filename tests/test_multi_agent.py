"""Several areas' agents in one process (``extods-agent --areas``): the coordinator cannot tell."""

from __future__ import annotations

import math
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from extods.net.launch import spawn
from extods.net.multi_agent import parse_area_list
from test_live import RUN_TIMEOUT_S, Live, read_csv, sim_reference, summary_of, write_case


@pytest.fixture
def processes(tmp_path: Path):
    handle = Live(tmp_path)
    yield handle
    handle.close()


def test_area_lists() -> None:
    assert parse_area_list("1-3,7,9-10") == [1, 2, 3, 7, 9, 10]
    assert parse_area_list("5") == [5]
    assert parse_area_list(" 4 , 1-2 ") == [1, 2, 4]
    for bad, why in (("3-1", "runs downwards"), ("1,,2", "empty entry"), ("1-3,2", "area 2 is listed twice"),
                     ("a", "not an area number"), ("0-2", "1..65535"), ("1-", "not an area number")):
        with pytest.raises(ValueError, match=why):
            parse_area_list(bad)


def agent_cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "extods.cli.agent", *args], capture_output=True, text=True,
                          timeout=120, check=False)


def test_usage_errors_are_one_line(tmp_path: Path) -> None:
    base = ["--coordinator", "127.0.0.1:9"]
    cases = [
        (["--areas", "1-2", "--key-file", str(tmp_path / "k")], "--key-file holds one area's key"),
        (["--areas", "1-2"], "give --key-dir DIR"),
        (["--areas", "2-1", "--key-dir", str(tmp_path)], "runs downwards"),
        (["--areas", "1-2", "--key-dir", str(tmp_path), "--setpoints-out", "sp.csv"], "must contain {area}"),
        (["--areas", "1-2", "--key-dir", str(tmp_path)], "area-1.key"),  # no such key file
        (["--area", "1"], "no link key"),
    ]
    for extra, expected in cases:
        res = agent_cli(*base, *extra)
        assert res.returncode == 2, (extra, res.stdout, res.stderr)
        assert expected in res.stderr and len(res.stderr.strip().splitlines()) == 1, (extra, res.stderr)
    res = agent_cli(*base, "--area", "1", "--areas", "1-2", "--key-dir", str(tmp_path))
    assert res.returncode == 2 and "not allowed with argument" in res.stderr


def run_deployment(live: Live, config: Path, out: Path, groups: list[list[int]]) -> tuple[dict, list]:
    """A coordinator and one agent process per group of areas (a group of one: plain ``--area N``)."""
    coordinator, port = live.coordinator(config, out, "--quiet", name=f"coordinator-{out.name}")
    processes = []
    for group in groups:
        name = f"agents-{out.name}-" + "-".join(map(str, group))
        common = ["--coordinator", f"127.0.0.1:{port}", "--hello-interval", "0.3",
                  "--setpoints-out", str(out.parent / f"{out.name}-sp-{{area}}.csv")]
        if len(group) == 1:
            cmd = [sys.executable, "-m", "extods.cli.agent", "--area", str(group[0]), "--key-file",
                   str(live.keys / f"area-{group[0]}.key"), *common]
            cmd[-1] = cmd[-1].replace("{area}", str(group[0]))
        else:
            cmd = [sys.executable, "-m", "extods.cli.agent", "--areas", ",".join(map(str, group)),
                   "--key-dir", str(live.keys), *common]
        child = spawn(cmd, name=name, log_path=live.tmp / f"{name}.log")
        live.children.append(child)
        processes.append(child)
    rc = coordinator.wait(RUN_TIMEOUT_S)
    assert rc == 0, coordinator.log_text() + "".join(p.log_text() for p in processes)
    for p in processes:
        assert p.wait(30) == 0, p.log_text()
    return summary_of(out), processes


@pytest.mark.slow
def test_multi_area_process_interoperates_with_single_agents(tmp_path: Path, processes: Live) -> None:
    live = processes
    config = write_case(tmp_path, areas=5)
    live.make_keys(config)
    single, _ = run_deployment(live, config, tmp_path / "single", [[1], [2], [3], [4], [5]])
    mixed, processes = run_deployment(live, config, tmp_path / "mixed", [[1, 2, 4, 5], [3]])
    sim = sim_reference(config)
    assert single["converged"] and mixed["converged"]
    assert mixed["iterations"] == single["iterations"] == sim["iterations"]
    assert math.isclose(mixed["objective"], single["objective"], rel_tol=1e-6)
    assert math.isclose(mixed["objective"], sim["objective"], rel_tol=1e-6)
    assert [a["area"] for a in mixed["areas"]] == [1, 2, 3, 4, 5]
    assert mixed["drops"] == {}
    # one process served four areas: a registration line and a clean exit for each, one socket each
    text = processes[0].log_text()
    for a in (1, 2, 4, 5):
        assert f"area {a}: registered with 127.0.0.1:" in text
        assert f"area {a}: exiting (shutdown: converged)" in text
    assert "area 3:" not in text
    # every area's agent wrote the setpoints the coordinator sent, as the single agents did
    for a in range(1, 6):
        got = read_csv(tmp_path / f"mixed-sp-{a}.csv")
        want = read_csv(tmp_path / f"single-sp-{a}.csv")
        assert [(r["pv"], r["phase"]) for r in got] == [(r["pv"], r["phase"]) for r in want]
        for g, w in zip(got, want, strict=True):
            assert math.isclose(float(g["p_kw"]), float(w["p_kw"]), rel_tol=1e-5, abs_tol=1e-5)


def test_sigterm_stops_every_agent_of_the_process(tmp_path: Path) -> None:
    from extods.net.keys import write_area_keys

    write_area_keys(tmp_path / "keys", [1, 2, 3])
    cmd = [sys.executable, "-m", "extods.cli.agent", "--areas", "1-3", "--coordinator", "127.0.0.1:9",
           "--key-dir", str(tmp_path / "keys"), "--hello-interval", "0.2"]
    child = spawn(cmd, name="agents", log_path=tmp_path / "agents.log")
    try:
        deadline = time.monotonic() + 60
        while "contacting the coordinator" not in child.log_text() and time.monotonic() < deadline:
            assert child.poll() is None, child.log_text()
            time.sleep(0.05)
        time.sleep(0.3)  # saying Hello to nobody (the line comes once the SIGTERM handler is in place)
        child.signal_group(signal.SIGTERM)
        assert child.wait(30) == 0, child.log_text()
    finally:
        child.stop(grace_s=1.0)
    text = child.log_text()
    for a in (1, 2, 3):
        assert f"area {a}: exiting (SIGTERM); 0 registration(s)" in text
