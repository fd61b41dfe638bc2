"""What two-way stamps can tell, live: real agent processes and UDP on 127.0.0.1 behind the user-space delay
line (the impairment shim), 3 areas, one run per clock source (issue 17, the first Done-when).

Areas 1 and 3 see 20 ms each way, area 2 5 ms down and 30 ms up. Every stamp is taken at its send (t1 per
area, the agent's t3) and at receipt, so a measured delay is the applied one, plus a stamping error that is
in every exchange, plus what the host adds: its wake-ups, which on a loaded machine reach milliseconds but
never take anything away. The checks therefore read the least-delayed exchanges: a one-way delay's minimum
over the run bounds its stamping error, and with one-way delays (``source = "system"``) the two minima
together bound the RTT's. The medians on an idle host are scripts/bench_stamps.py's.

- nothing is lost: no RTT below its applied delay;
- ``"system"``: dD and dU within 2 ms of 20/20 and of 5/30 ms, the RTT's stamping error within 1 ms;
- ``"estimated"``: the symmetric areas' dD and dU within 2 ms of 20 ms; for the asymmetric area the summary
  says the split is not measured and states its bound (the offset estimate carries half the asymmetry,
  -12.5 ms, within that bound) instead of a dD/dU mean.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from test_live import extods, read_csv, run_cmd, summary_of, write_case, write_impairment

pytestmark = pytest.mark.slow

DELAYS = """
[defaults]
downlink = { dist = "constant", value_s = 0.020 }
uplink = { dist = "constant", value_s = 0.020 }

[areas.2]
downlink = { dist = "constant", value_s = 0.005 }
uplink = { dist = "constant", value_s = 0.030 }
"""
APPLIED_S = {1: (0.020, 0.020), 2: (0.005, 0.030), 3: (0.020, 0.020)}  # (down, up) per area
MS = 1e-3


def live_run(tmp_path: Path, source: str) -> tuple[dict[str, Any], dict[int, list[dict[str, float]]]]:
    config = write_case(tmp_path, max_iter=40, name=f"case-{source}.toml")
    config.write_text(config.read_text(encoding="utf-8") + f'\n[clock]\nsource = "{source}"\n', encoding="utf-8")
    imp = write_impairment(tmp_path, DELAYS)
    out = tmp_path / source
    res = run_cmd(extods("run", "--config", str(config), "--policy", "wait-all", "--impairment", str(imp),
                         "--out", str(out), "--quiet", "--no-plots"))
    assert res.returncode in (0, 1), res.stderr  # 40 iterations: converged or not, every one is measured
    assert "Traceback" not in res.stderr, res.stderr
    rows: dict[int, list[dict[str, float]]] = {a: [] for a in APPLIED_S}
    for r in read_csv(out / "area_iterations.csv"):
        if r["outcome"] in ("on_time", "late") and r["retransmitted"] == "0":
            rows[int(r["area"])].append({k: float(r[k]) for k in ("rtt_s", "dd_s", "du_s")})
    assert all(len(v) >= 10 for v in rows.values()), {a: len(v) for a, v in rows.items()}
    return summary_of(out), rows


def least(rows: list[dict[str, float]], key: str) -> float:
    return min(r[key] for r in rows)


def check_nothing_lost(rows: dict[int, list[dict[str, float]]]) -> None:
    for area, (down, up) in APPLIED_S.items():
        assert least(rows[area], "rtt_s") >= down + up - 1e-4, (area, least(rows[area], "rtt_s"))


def test_system_clocks_split_symmetric_and_asymmetric_delays_one_way(tmp_path: Path) -> None:
    summary, rows = live_run(tmp_path, "system")
    check_nothing_lost(rows)
    assert summary["clock_source"] == "system" and "measured one way" in summary["clock_note"]
    areas = {a["area"]: a for a in summary["areas"]}
    for area, (down, up) in APPLIED_S.items():
        excess_down = least(rows[area], "dd_s") - down
        excess_up = least(rows[area], "du_s") - up
        assert -1e-4 <= excess_down <= 2 * MS and -1e-4 <= excess_up <= 2 * MS, (area, excess_down, excess_up)
        assert excess_down + excess_up <= 1 * MS, (area, excess_down, excess_up)  # the RTT's stamping error
        assert areas[area]["dd_du_measured"] and areas[area]["dd_du_error_bound_s"] is None
        assert areas[area]["clock_offset_at_least_s"] == 0.0  # one host, one clock: nothing says otherwise
    assert areas[2]["dd_mean_s"] < areas[2]["du_mean_s"]


def test_estimated_clocks_state_the_asymmetry_bound_instead_of_a_split(tmp_path: Path) -> None:
    summary, rows = live_run(tmp_path, "estimated")
    check_nothing_lost(rows)
    assert summary["clock_source"] == "estimated" and "not measured" in summary["clock_note"]
    areas = {a["area"]: a for a in summary["areas"]}
    for area in (1, 3):  # symmetric: the estimate is right, and so is the split
        excess_down, excess_up = least(rows[area], "dd_s") - 0.020, least(rows[area], "du_s") - 0.020
        assert abs(excess_down) <= 2 * MS and abs(excess_up) <= 2 * MS, (area, excess_down, excess_up)
    a2 = areas[2]
    assert not a2["dd_du_measured"] and a2["dd_mean_s"] is None and a2["du_mean_s"] is None
    bound = a2["dd_du_error_bound_s"]
    assert bound == a2["clock_offset_bound_s"] and 0.0175 - 1e-4 <= bound <= 0.0175 + 2 * MS  # half of 35 ms
    # the clocks agree, yet the estimate is half the asymmetry, (5 - 30) / 2 ms: two-way stamps cannot tell
    assert a2["clock_offset_s"] == pytest.approx(-0.0125, abs=1 * MS) and abs(a2["clock_offset_s"]) <= bound
    # the trace's split is the estimate's: wrong (17.5 / 17.5 ms), by no more than the bound
    assert least(rows[2], "dd_s") > 0.015 and least(rows[2], "dd_s") - 0.005 <= bound + 1 * MS
