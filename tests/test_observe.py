"""--metrics and --status (docs/monitoring.md): a live ``extods-coordinator --serve`` day on loopback scraped
with prometheus_client's parser and its status page rendered by headless Chromium; the token and the agent
without prometheus-client."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SMARTDS = ROOT / "configs" / "smartds_4area.toml"
AREAS = ("1", "2", "3", "4")
ENDPOINT = re.compile(r": (metrics|status page) on (http://\S+)")

# every family of docs/monitoring.md's coordinator table, with the labels its samples carry
COORDINATOR_FAMILIES = {
    "extods_rounds": set(), "extods_iteration": set(), "extods_threshold_seconds": set(),
    "extods_primal_residual": set(), "extods_dual_residual": set(), "extods_phase": {"phase"},
    "extods_solves": {"status"}, "extods_periods": set(), "extods_fallback": {"fallback"},
    "extods_period_objective": set(), "extods_period_iterations": set(), "extods_period_v_min_pu": set(),
    "extods_period_v_max_pu": set(), "extods_datagrams_received": set(), "extods_datagrams_sent": {"area"},
    "extods_datagrams_dropped": {"reason"}, "extods_area_updates": {"area", "outcome"}, "extods_area_lu": {"area"},
    "extods_area_registered": {"area"}, "extods_area_missing_periods": {"area"}, "extods_areas_registered": set(),
    "extods_areas_missing": set(), "extods_area_rtt_seconds": {"area"}, "extods_area_downlink_delay_seconds": {"area"},
    "extods_area_uplink_delay_seconds": {"area"}, "extods_area_local_solve_seconds": {"area"},
    "extods_area_delay_seconds": {"area"},
}
PER_AREA = {name for name, labels in COORDINATOR_FAMILIES.items() if "area" in labels}
AGENT_FAMILIES = {"extods_agent_solves": {"area", "status"}, "extods_agent_solve_seconds": {"area"},
                  "extods_agent_datagrams_dropped": {"area", "reason"}, "extods_agent_registered": {"area"}}


def _get(url: str) -> str:
    with urllib.request.urlopen(url, timeout=10) as r:
        return r.read().decode()


def _scrape(url: str) -> dict:
    from prometheus_client.parser import text_string_to_metric_families

    return {f.name: f for f in text_string_to_metric_families(_get(url))}


def _value(families: dict, name: str) -> float:
    return sum(s.value for s in families[name].samples if s.name in (name, name + "_total"))


def _endpoints(child, deadline: float) -> dict[str, str]:
    while time.monotonic() < deadline:
        found = dict(ENDPOINT.findall(child.log_text()))
        if len(found) == 2:
            return found
        assert child.poll() is None, child.log_text()
        time.sleep(0.05)
    raise AssertionError(child.log_text())


def _chromium() -> str | None:
    found = shutil.which("chromium") or shutil.which("chromium-browser")
    if found is None:
        if os.environ.get("EXTODS_REQUIRE_CHROMIUM"):
            pytest.fail("chromium is not installed (.ci/run installs it)")
        pytest.skip("chromium is not installed (.ci/run installs it: apt-get install chromium)")
    return found


def _browser(chromium: str, url: str, *args: str) -> str:
    """The page as headless Chromium renders it after 3 s of the page's time (its polls included)."""
    res = subprocess.run([chromium, "--headless", "--no-sandbox", "--disable-gpu", "--no-first-run",
                          "--virtual-time-budget=3000", *args, url], capture_output=True, text=True,
                         timeout=120, check=False)
    assert res.returncode == 0, res.stderr[-2000:]
    return res.stdout


def _round(dom: str) -> int:
    found = re.findall(r'id="current-round">round k = (\d+)', dom)
    assert found, dom[-3000:]
    return int(found[0])


@pytest.mark.slow
def test_a_served_day_is_scraped_and_its_status_page_renders_and_updates_in_chromium(tmp_path):
    from extods.net.keys import write_area_keys
    from extods.net.launch import agent_command, spawn

    chromium = _chromium()
    keys, out = tmp_path / "keys", tmp_path / "out"
    write_area_keys(keys, range(1, 5))
    watch = ["--metrics", "127.0.0.1:0", "--status", "127.0.0.1:0"]
    coord = spawn([sys.executable, "-m", "extods.cli.coordinator", "--config", str(SMARTDS), "--serve", "--replay",
                   "--key-dir", str(keys), "--out", str(out), "--port", "0", "--host", "127.0.0.1", "--quiet",
                   *watch], name="coordinator", log_path=tmp_path / "coordinator.log")
    children = [coord]
    try:
        deadline = time.monotonic() + 240
        urls = _endpoints(coord, deadline)
        port = None
        while port is None:
            m = re.search(r"listening on udp 127\.0\.0\.1:(\d+)", coord.log_text())
            port = int(m.group(1)) if m else None
            assert coord.poll() is None and time.monotonic() < deadline, coord.log_text()
            time.sleep(0.05)
        for a in (1, 2, 3, 4):
            cmd = agent_command(a, f"127.0.0.1:{port}", keys / f"area-{a}.key", seed=a, hello_interval_s=0.3)
            children.append(spawn(cmd + (watch if a == 1 else []), name=f"agent-{a}",
                                  log_path=tmp_path / f"agent-{a}.log"))
        agent_urls = _endpoints(children[1], deadline)
        while True:  # a scrape during the day, once two periods have ended
            families = _scrape(urls["metrics"])
            if _value(families, "extods_periods") >= 2:
                break
            assert coord.poll() is None and time.monotonic() < deadline, coord.log_text()
            time.sleep(0.2)
        for name, labels in COORDINATOR_FAMILIES.items():
            assert name in families, name
            samples = families[name].samples
            assert samples, name
            for s in samples:
                assert set(s.labels) - {"le"} == labels, (name, s.labels)
        for name in PER_AREA:
            assert {s.labels["area"] for s in families[name].samples} == set(AREAS), name
        assert _value(families, "extods_rounds") >= 2 and _value(families, "extods_areas_registered") == 4
        assert _value(families, "extods_datagrams_received") > 0
        assert all(s.value == 0 for s in families["extods_area_missing_periods"].samples)
        lu = {s.labels["area"]: s.value for s in families["extods_area_lu"].samples}
        assert all(v >= 2 for v in lu.values()), lu
        agent = _scrape(agent_urls["metrics"])
        for name, labels in AGENT_FAMILIES.items():
            assert name in agent and agent[name].samples, name
            for s in agent[name].samples:
                assert set(s.labels) - {"le"} == labels, (name, s.labels)
        assert _value(agent, "extods_agent_solves") >= 2

        shot = tmp_path / "status.png"  # the test's artifact (a look at the page as an operator sees it)
        first = _browser(chromium, urls["status page"], "--window-size=1200,1400", f"--screenshot={shot}",
                         "--dump-dom")
        assert shot.stat().st_size > 1000
        for a in AREAS:
            assert f'id="area-{a}"' in first, first[-3000:]
        assert 'id="period-0"' in first
        assert int(re.search(r'data-polls="(\d+)"', first).group(1)) >= 1  # it fetched status.json and re-rendered
        k_first = _round(first)
        while json.loads(_get(urls["status page"] + "status.json"))["iteration"] <= k_first:
            assert coord.poll() is None and time.monotonic() < deadline, coord.log_text()
            time.sleep(0.2)
        second = _browser(chromium, urls["status page"], "--dump-dom")
        assert _round(second) > k_first
        for a in AREAS:
            assert f'id="area-{a}"' in second
        mine = json.loads(_get(agent_urls["status page"] + "status.json"))
        assert mine["kind"] == "agent" and mine["area"] == 1 and mine["solves"] >= 2
    finally:
        for child in children:
            child.stop(grace_s=2.0)


def test_the_status_page_needs_its_token_and_refuses_an_open_bind_without_one():
    from extods.observe.http import EndpointError, status_endpoint

    with pytest.raises(EndpointError, match="needs a token"):
        status_endpoint("192.0.2.1", 0, dict, token=None)  # refused before any bind
    endpoint = status_endpoint("127.0.0.1", 0, lambda: {"kind": "coordinator", "areas": []}, token="s3cret")
    try:
        with pytest.raises(urllib.error.HTTPError) as err:
            _get(endpoint.url("/status.json"))
        assert err.value.code == 403
        assert json.loads(_get(endpoint.url("/status.json?token=s3cret")))["kind"] == "coordinator"
        page = _get(endpoint.url("/?token=s3cret"))
        assert "<script" in page and "http://" not in page and "https://" not in page  # no external assets
    finally:
        endpoint.close()


def test_an_agent_without_prometheus_client_says_that_metrics_needs_it(tmp_path, monkeypatch, capsys):
    from extods.cli.agent import main
    from extods.net.keys import write_area_keys

    write_area_keys(tmp_path, [1])
    monkeypatch.setitem(sys.modules, "prometheus_client", None)  # import fails as if not installed
    code = main(["--area", "1", "--coordinator", "127.0.0.1:9", "--key-dir", str(tmp_path),
                 "--metrics", "127.0.0.1:0"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "--metrics needs the prometheus-client package" in err[0]


def test_the_docs_name_every_metric_and_the_dashboard_and_alert_use_only_documented_ones():
    doc = (ROOT / "docs" / "monitoring.md").read_text()
    documented = {re.sub(r"_total$", "", n) for n in re.findall(r"`(extods_[a-z_]+)`", doc)}
    for name in {*COORDINATOR_FAMILIES, *AGENT_FAMILIES}:
        assert name in documented, name
    dashboard = json.loads((ROOT / "docs" / "grafana-extods.json").read_text())
    exprs = " ".join(t["expr"] for p in dashboard["panels"] for t in p["targets"])
    alerts = (ROOT / "docs" / "prometheus-alerts.yml").read_text()
    used = {re.sub(r"_(total|bucket|sum|count)$", "", n) for n in re.findall(r"extods_[a-z_]+", exprs + alerts)}
    assert used and used <= documented, used - documented
    assert "extods_area_missing_periods >= 2" in alerts


def test_the_status_page_serves_the_figures_its_snapshot_lists_and_nothing_else(tmp_path):
    from extods.observe.http import status_endpoint

    (tmp_path / "figures").mkdir()
    png = b"\x89PNG\r\n\x1a\n" + bytes(range(64))
    (tmp_path / "figures" / "run_lu.png").write_bytes(png)
    (tmp_path / "secret.txt").write_text("not for the page")
    snapshot = {"kind": "coordinator", "areas": [], "figures": ["figures/run_lu.png"]}
    endpoint = status_endpoint("127.0.0.1", 0, lambda: snapshot, token=None, files=tmp_path)
    try:
        with urllib.request.urlopen(endpoint.url("/figures/figures/run_lu.png"), timeout=10) as r:
            assert r.read() == png and r.headers["Content-Type"] == "image/png"
        for path in ("/figures/secret.txt", "/figures/../secret.txt", "/figures/figures%2F..%2Fsecret.txt"):
            with pytest.raises(urllib.error.HTTPError) as err:
                _get(endpoint.url(path))
            assert err.value.code == 404, path
    finally:
        endpoint.close()
