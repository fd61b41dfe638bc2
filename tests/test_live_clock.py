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
- ``"estimated"``: every area's bound is half the RTT of the filter's best exchange; on the symmetric areas the
  estimate (and so the split) is off only by half that exchange's queueing (on a loaded host it can exceed
  the 2 ms an idle one keeps); for the asymmetric area the summary says the split is not measured and states
  its bound (the offset estimate carries half the asymmetry, -12.5 ms, within that bound) instead of a dD/dU
  mean.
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
    config = write_case(tmp_path, max_iter=60, name=f"case-{source}.toml")
    config.write_text(config.read_text(encoding="utf-8") + f'\n[clock]\nsource = "{source}"\n', encoding="utf-8")
    imp = write_impairment(tmp_path, DELAYS)
    out = tmp_path / source
    res = run_cmd(extods("run", "--config", str(config), "--policy", "wait-all", "--impairment", str(imp),
                         "--out", str(out), "--quiet", "--no-plots"))
    assert res.returncode in (0, 1), res.stderr  # 60 iterations at most: converged or not, every one is measured
    assert "Traceback" not in res.stderr, res.stderr
    rows: dict[int, list[dict[str, float]]] = {a: [] for a in APPLIED_S}
    for r in read_csv(out / "area_iterations.csv"):
        if r["outcome"] in ("on_time", "late") and r["retransmitted"] == "0":
            rows[int(r["area"])].append({k: float(r[k]) for k in ("k", "rtt_s", "dd_s", "du_s")})
    for samples in rows.values():
        samples.sort(key=lambda r: r["k"])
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
    for area, (down, up) in APPLIED_S.items():  # the bound is half the RTT of the filter's best exchange
        bound = areas[area]["clock_offset_bound_s"]  # (its window: the last 16 delay samples)
        assert bound == pytest.approx(least(rows[area][-16:], "rtt_s") / 2, abs=1e-6), area
        assert bound >= (down + up) / 2 - 1e-4 and areas[area]["dd_du_error_bound_s"] == bound
    for area in (1, 3):  # symmetric: the estimate is off only by half the one-sided queueing of that exchange
        queueing_s = areas[area]["clock_offset_bound_s"] - 0.020  # (a few tenths of a ms on an idle host)
        assert abs(areas[area]["clock_offset_s"]) <= queueing_s + 1e-4, (area, areas[area])
    a2 = areas[2]
    assert not a2["dd_du_measured"] and a2["dd_mean_s"] is None and a2["du_mean_s"] is None
    bound = a2["dd_du_error_bound_s"]
    # the clocks agree, yet the estimate is half the asymmetry, (5 - 30) / 2 ms (give or take half the queueing
    # of the exchange it comes from): two-way stamps cannot tell; the true offset, 0, is within the bound
    assert abs(a2["clock_offset_s"] + 0.0125) <= bound - 0.0175 + 1e-4, a2
    assert abs(a2["clock_offset_s"]) <= bound
    # the trace's split is the estimate's (about 17.5 / 17.5 ms), not the true 5 / 30 ms
    assert least(rows[2], "dd_s") > 0.010 and least(rows[2], "du_s") < 0.025
