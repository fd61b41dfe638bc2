"""``--log-format json`` on the coordinator and the agents: one JSON object per line (time, level, area, event)."""

from __future__ import annotations

import datetime as dt
import io
import json
from pathlib import Path

import pytest

from extods.cli.logs import JsonLines
from test_live import AREAS, RUN_TIMEOUT_S, Live, live, summary_of, write_case

__all__ = ["live"]  # the fixture, shared with test_live.py


def parse_lines(text: str) -> list[dict]:
    objects = [json.loads(line) for line in text.splitlines() if line.strip()]  # every line is one object
    for obj in objects:
        assert set(obj) == {"time", "level", "area", "event"}, obj
        assert obj["level"] in ("debug", "info", "warning", "error"), obj
        assert dt.datetime.fromisoformat(obj["time"].replace("Z", "+00:00")).tzinfo is not None
    return objects


def test_json_lines_cut_the_program_name_and_read_the_level_and_area():
    out = io.StringIO()
    stream = JsonLines(out, "extods-agent", default_level="warning")
    stream.write("extods-agent: area 3: registered with 127.0.0.1:5000\nextods-agent: WARNING: cannot enc")
    stream.write("ode\nextods-agent: error: --area 0: area numbers are 1..65535\n\n")
    got = parse_lines(out.getvalue())
    assert [(o["level"], o["area"], o["event"]) for o in got] == [
        ("warning", 3, "area 3: registered with 127.0.0.1:5000"), ("warning", None, "cannot encode"),
        ("error", None, "error: --area 0: area numbers are 1..65535")]


@pytest.mark.slow
def test_a_live_run_with_json_logs_writes_only_json_objects(tmp_path: Path, live: Live) -> None:
    config = write_case(tmp_path)
    live.make_keys(config)
    out = tmp_path / "out"
    coordinator, port = live.coordinator(config, out, "--policy", "wait-all", "--log-format", "json")
    agents = [live.agent(a, port, "--log-format", "json") for a in range(1, AREAS + 1)]
    assert coordinator.wait(RUN_TIMEOUT_S) == 0, coordinator.log_text()
    assert summary_of(out)["converged"]
    lines = parse_lines(coordinator.log_text())
    assert any(o["event"].startswith("listening on udp 127.0.0.1:") and o["area"] is None for o in lines)
    for area, agent in enumerate(agents, start=1):
        assert agent.wait(20) == 0, agent.log_text()
        events = parse_lines(agent.log_text())
        assert any("registered with" in o["event"] and o["area"] == area and o["level"] == "info" for o in events)
        assert any(o["event"].startswith(f"area {area}: exiting") for o in events), events
