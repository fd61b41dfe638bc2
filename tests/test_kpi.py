"""Radio KPIs: ``extods-agent --kpi-cmd`` with a fake ``mmcli`` puts RSRP/SINR into area_iterations.csv; a
command that hangs never delays an update."""

from __future__ import annotations

import stat
from pathlib import Path

import numpy as np
import pytest

from extods.area.kpi import KpiPoller, parse_kpi_output
from extods.wire.body import MalformedBody, MsgType, decode_body, encode_body
from extods.wire.messages import LocalUpdate
from test_live import RUN_TIMEOUT_S, Live, live, read_csv, summary_of, write_case

__all__ = ["live"]  # the fixture, shared with test_live.py

# the shapes of ModemManager's JSON (mmcli -m 0 --signal-get --output-json; mmcli -m 0 --output-json;
# mmcli -m 0 --location-get --output-json), trimmed to the keys the parser reads and a few it must skip
SIGNAL_JSON = """{"modem": {"signal": {"refresh": {"rate": "5"},
  "gsm": {"rssi": "--", "error-rate": "--"}, "umts": {"rssi": "--", "ecio": "--", "error-rate": "--"},
  "lte": {"rsrp": "-95.50", "rsrq": "-11.00", "snr": "12.25", "rssi": "-67.00", "error-rate": "--"},
  "5g": {"rsrp": "--", "rsrq": "--", "snr": "--", "error-rate": "--"}}}}"""
MODEM_JSON = """{"modem": {"generic": {"access-technologies": ["lte"], "state": "connected",
  "signal-quality": {"value": "64", "recent": "yes"}}, "3gpp": {"operator-name": "Op"}}}"""
LOCATION_JSON = """{"modem": {"location": {"3gpp": {"cid": "01A2D001", "lac": "0000", "mcc": "001", "mnc": "01",
  "tac": "00A1B2"}}}}"""


def fake_mmcli(tmp_path: Path, body: str, name: str = "mmcli") -> Path:
    path = tmp_path / name
    path.write_text("#!/bin/sh\n" + body, encoding="utf-8")
    path.chmod(path.stat().st_mode | stat.S_IXUSR)
    return path


def test_mmcli_json_is_parsed_into_the_kpis():
    got = parse_kpi_output(SIGNAL_JSON + "\n" + MODEM_JSON + "\n" + LOCATION_JSON)
    assert got == {"rsrp_dbm": -95.5, "rsrq_db": -11.0, "sinr_db": 12.25, "rssi_dbm": -67.0, "rat": "lte",
                   "cell_id": "01A2D001"}
    # ModemManager's "--" (not known) gives no value, never a guess; 5G first when it has one
    assert parse_kpi_output('{"modem": {"signal": {"lte": {"rsrp": "--"}}}}') == {}
    nr = parse_kpi_output('{"modem": {"signal": {"lte": {"rsrp": "-99"}, "5g": {"rsrp": "-80", "snr": "--"}}}}')
    assert nr == {"rsrp_dbm": -80.0}
    assert parse_kpi_output('{"rsrp_dbm": -101, "rat": "nr5g"}') == {"rsrp_dbm": -101.0, "rat": "nr5g"}
    with pytest.raises(ValueError):
        parse_kpi_output("modem not found")


def test_local_update_carries_the_kpis_as_an_optional_eighth_element():
    base = LocalUpdate(iteration=3, gamma=np.ones(2), t2=1.0, t3=2.0, t_lo_s=0.1, status="Solved", objective=0.5)
    with_kpi = LocalUpdate(iteration=3, gamma=np.ones(2), t2=1.0, t3=2.0, t_lo_s=0.1, status="Solved",
                           objective=0.5, kpi=(("rsrp_dbm", -95.5), ("rat", "lte")))
    assert len(encode_body(base)) == 7  # without KPIs: the body as before
    body = encode_body(with_kpi)
    assert body[7] == {"rsrp_dbm": -95.5, "rat": "lte"}
    assert decode_body(MsgType.LOCAL_UPDATE, body, iteration=3) == with_kpi
    # a newer agent's unknown KPI is ignored; a known one of the wrong kind is malformed
    body[7]["tx_power_dbm"] = 3.0
    assert decode_body(MsgType.LOCAL_UPDATE, body, iteration=3).kpi == with_kpi.kpi
    body[7]["rsrp_dbm"] = "strong"
    with pytest.raises(MalformedBody):
        decode_body(MsgType.LOCAL_UPDATE, body, iteration=3)


def test_a_failing_or_hanging_command_is_logged_once_and_keeps_the_last_values(tmp_path: Path):
    good = fake_mmcli(tmp_path, f"cat <<'EOF'\n{SIGNAL_JSON}\nEOF\n")
    lines: list[str] = []
    poller = KpiPoller(str(good), interval_s=1.0, warn=lines.append)
    poller.poll_once()
    assert dict(poller.latest())["rsrp_dbm"] == -95.5
    poller.argv = [str(fake_mmcli(tmp_path, "echo 'error: no modem found' >&2; exit 1\n", "bad"))]
    poller.poll_once()
    poller.argv = [str(fake_mmcli(tmp_path, "sleep 600\n", "hang"))]
    poller.timeout_s = 0.2
    poller.poll_once()  # killed after its timeout (its whole session: the shell's sleep too)
    assert dict(poller.latest())["rsrp_dbm"] == -95.5  # the last good values are kept
    assert poller.failures == 2 and len(lines) == 1 and "exit status 1" in lines[0]  # once a minute


@pytest.mark.slow
def test_agents_with_a_fake_mmcli_put_rsrp_and_sinr_into_area_iterations(tmp_path: Path, live: Live) -> None:
    config = write_case(tmp_path)
    live.make_keys(config)
    mmcli = fake_mmcli(tmp_path, f"cat <<'EOF'\n{SIGNAL_JSON}\n{MODEM_JSON}\nEOF\n")
    hang = fake_mmcli(tmp_path, "sleep 600\n", "hang")
    out = tmp_path / "out"
    # a 1.5 s threshold: a command that held the agent's event loop for its 3 s timeout would make area 1 late
    coordinator, port = live.coordinator(config, out, "--threshold", "1.5")
    live.agent(1, port, "--kpi-cmd", str(hang), "--kpi-interval", "3")
    for a in (2, 3):
        live.agent(a, port, "--kpi-cmd", f"{mmcli} -m 0 --signal-get --output-json", "--kpi-interval", "0.5")
    assert coordinator.wait(RUN_TIMEOUT_S) == 0, coordinator.log_text()
    summary = summary_of(out)
    assert summary["converged"]
    rows = read_csv(out / "area_iterations.csv")
    assert list(rows[0])[-6:] == ["rsrp_dbm", "rsrq_db", "sinr_db", "rssi_dbm", "rat", "cell_id"]
    area1 = [r for r in rows if r["area"] == "1"]
    assert area1 and all(r["outcome"] == "on_time" for r in area1)  # the hanging command delayed nothing
    assert all(r["rsrp_dbm"] == "" for r in area1)  # no KPI ever read: nothing claimed
    for a in ("2", "3"):
        last = [r for r in rows if r["area"] == a][-1]
        assert (last["rsrp_dbm"], last["sinr_db"], last["rat"]) == ("-95.5", "12.25", "lte")
