"""Attackers with real processes on loopback.

Every process is real (``extods-coordinator`` and ``extods-agent``), every datagram goes over UDP on
127.0.0.1, and every wait has a bound.
"""

from __future__ import annotations

import csv
import math
import sys
import tomllib
from pathlib import Path
from typing import Any

import pytest

from extods.net.launch import ChildProcess, agent_command, spawn
from test_live import (
    AREAS,
    RUN_TIMEOUT_S,
    Live,
    dump_toml,
    live,
    sim_reference,
    summary_of,
    write_case,
)

pytestmark = pytest.mark.slow
__all__ = ["live"]  # the fixture, shared with test_live.py


# ==================================================================================================
# Insiders: an agent with a valid key that lies in what it reports (issue 8, "the coordinator
# verifies, not trusts"). The insider is tests/insider_agent.py: the real agent CLI with its solve
# output patched (test-only; nothing in the package can make an agent lie). In the 3-area case area 3
# sits between areas 1 and 2 and holds 12 PV units.
# ==================================================================================================
INSIDER_SCRIPT = Path(__file__).resolve().parent / "insider_agent.py"
INSIDER_AREA = 3
IMPLAUSIBLE_LIMIT = 5  # the [verify] default


def insider_case(tmp_path: Path, *, epsilon: float | None = None) -> Path:
    path = write_case(tmp_path)
    if epsilon is not None:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
        data["admm"]["epsilon"] = epsilon
        path.write_text(dump_toml(data), encoding="utf-8")
    return path


def start_insider(live: Live, port: int, lie: str) -> ChildProcess:
    honest = agent_command(INSIDER_AREA, f"127.0.0.1:{port}", live.keys / f"area-{INSIDER_AREA}.key",
                           seed=INSIDER_AREA, hello_interval_s=0.3)
    assert honest[1:3] == ["-m", "extods.cli.agent"]
    cmd = [sys.executable, str(INSIDER_SCRIPT), lie, *honest[3:]]
    child = spawn(cmd, name="insider", log_path=live.tmp / "insider.log")
    live.children.append(child)
    live.agents[INSIDER_AREA] = child
    return child


def run_with_insider(tmp_path: Path, live: Live, lie: str, config: Path) -> tuple[int | None, dict[str, Any], Path]:
    live.make_keys(config)
    out = tmp_path / "out"
    coordinator, port = live.coordinator(config, out)
    for a in range(1, AREAS + 1):
        if a == INSIDER_AREA:
            start_insider(live, port, lie)
        else:
            live.agent(a, port, "--setpoints-out", str(tmp_path / f"agent-{a}.csv"))
    rc = coordinator.wait(RUN_TIMEOUT_S)
    assert rc is not None, "the coordinator did not end:\n" + coordinator.log_text()[-3000:]
    assert "TEST-ONLY" in live.agents[INSIDER_AREA].log_text()
    return rc, summary_of(out), out


def read_rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


@pytest.mark.parametrize(
    ("lie", "status"),
    [
        ("bias", "inconsistent"),  # plausible values, consensus reached: the final audit names it
        ("objective", "implausible"),  # +1 is above what the area's QP can reach inside the band
        ("setpoints", "implausible"),  # 1e9 kW for units rated 50-500 kVA
        ("huge", "implausible"),  # gamma 1e300: never reaches the other areas' solves
    ],
)
def test_an_insider_never_yields_converged_with_a_wrong_result(tmp_path: Path, live: Live, lie: str,
                                                               status: str) -> None:
    rc, summary, out = run_with_insider(tmp_path, live, lie, insider_case(tmp_path))
    assert rc == 1 and not summary["converged"], summary["message"]
    assert summary["status"] == status
    assert f"area {INSIDER_AREA}" in summary["message"]
    by_area = {a["area"]: a for a in summary["areas"]}
    assert all(by_area[a]["implausible"] == 0 for a in by_area if a != INSIDER_AREA)
    if status == "implausible":
        assert by_area[INSIDER_AREA]["implausible"] == IMPLAUSIBLE_LIMIT
        rows = read_rows(out / "area_iterations.csv")
        assert [r["outcome"] for r in rows if r["area"] == str(INSIDER_AREA)] == ["implausible"] * IMPLAUSIBLE_LIMIT
    else:  # the audit: the insider's gamma is 0.01 off its own problem's solution; the others agree
        check = summary["final_check"]
        assert check["disagreeing_areas"] == [INSIDER_AREA] and not check["agrees"]
        assert math.isclose(check["audit"][str(INSIDER_AREA)]["gamma"], 0.01, rel_tol=1e-6)
    # nothing absurd is written or applied, and nobody is told the run converged
    for row in read_rows(out / "setpoints.csv"):
        assert abs(float(row["p_kw"])) < 1e3 and abs(float(row["q_kvar"])) < 1e3
    applied_rows = 0
    for a in range(1, AREAS + 1):
        if a != INSIDER_AREA:
            assert live.agents[a].wait(30) == 0, live.agents[a].log_text()[-2000:]  # it has applied them
            applied = read_rows(tmp_path / f"agent-{a}.csv")
            assert all(r["converged"] == "0" for r in applied)
            applied_rows += len(applied)
    assert applied_rows > 0  # area 1's 8 units got their (not converged) setpoints


def test_a_rejected_lie_costs_nothing_once_the_insider_recovers(tmp_path: Path, live: Live) -> None:
    """Gamma 1e300 in iterations 3..6 (4 in a row, under the limit): dropped, then the area is honest.

    At epsilon 1e-6 the run converges to the clean run's objective within 1e-6 (measured: ~1e-10).
    """
    config = insider_case(tmp_path, epsilon=1e-6)
    rc, summary, out = run_with_insider(tmp_path, live, "huge:3-6", config)
    assert rc == 0 and summary["converged"] and summary["final_check"]["agrees"], summary["message"]
    by_area = {a["area"]: a for a in summary["areas"]}
    assert by_area[INSIDER_AREA]["implausible"] == 4
    rows = [r for r in read_rows(out / "area_iterations.csv") if r["area"] == str(INSIDER_AREA)]
    assert [int(r["k"]) for r in rows if r["outcome"] == "implausible"] == [3, 4, 5, 6]
    clean = sim_reference(config)
    assert clean["converged"]
    assert math.isclose(summary["objective"], clean["objective"], rel_tol=1e-6)
