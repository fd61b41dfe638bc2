"""Live runs under user-space impairment: thresholds against slow areas, random loss, clock offsets.

Real processes and UDP on 127.0.0.1 (``extods run``); the impairment is scaled down from the paper's
regime so that a run takes seconds.
"""

from __future__ import annotations

import math
import statistics
from pathlib import Path

import pytest

from test_live import (
    AREAS,
    count_rows,
    extods,
    read_csv,
    run_cmd,
    sim_reference,
    summary_of,
    write_case,
    write_impairment,
)

pytestmark = pytest.mark.slow

# Area 1 (the largest) computes for 80 ms, the others for 10 ms; a few ms of delay each way.
SLOW_AREA_1 = """
[defaults]
downlink = { dist = "uniform", low_s = 0.002, high_s = 0.006 }
uplink = { dist = "uniform", low_s = 0.002, high_s = 0.006 }
compute = { dist = "constant", value_s = 0.010 }

[areas.1]
compute = { dist = "constant", value_s = 0.080 }
"""


def _run(tmp_path: Path, config: Path, impairment: Path, *policy: str, name: str = "out") -> tuple[int, Path]:
    out = tmp_path / name
    res = run_cmd(extods("run", "--config", str(config), *policy, "--impairment", str(impairment), "--out", str(out),
                         "--quiet", "--no-plots"))
    assert "Traceback" not in res.stderr, res.stderr
    return res.returncode, out


def test_static_threshold_below_the_slowest_area_does_not_converge(tmp_path: Path) -> None:
    max_iter = 15
    config = write_case(tmp_path, max_iter=max_iter)
    # Area 1's solve is stretched to 400 ms; the others' (10 ms modelled, a real Clarabel solve) stay far below the
    # 150 ms window even when a loaded host makes a real solve take tens of ms (a 40 ms window against a 10 ms
    # solve failed in CI: on a loaded host area 2's real solves exceeded it in 12 of 15 rounds).
    imp = write_impairment(tmp_path, SLOW_AREA_1.replace("value_s = 0.080", "value_s = 0.400"))
    code, out = _run(tmp_path, config, imp, "--threshold", "0.15")
    assert code == 1
    summary = summary_of(out)
    assert summary["status"] == "max_iter" and summary["iterations"] == max_iter and not summary["converged"]
    areas = {a["area"]: a for a in summary["areas"]}
    assert areas[1]["lu_percent"] == 0.0  # its D (> 400 ms) is always above the 150 ms window
    assert areas[1]["late"] + areas[1]["lost"] == max_iter
    assert areas[2]["lu_percent"] > 50 and areas[3]["lu_percent"] > 50
    rows = read_csv(out / "area_iterations.csv")
    assert {r["outcome"] for r in rows if r["area"] == "1"} <= {"late", "lost"}
    assert all(float(r["t_lo_s"]) >= 0.400 for r in rows if r["area"] == "1" and r["outcome"] == "late")


def test_static_threshold_comfortably_above_the_slowest_area_converges(tmp_path: Path) -> None:
    config = write_case(tmp_path)
    imp = write_impairment(tmp_path, SLOW_AREA_1)
    code, out = _run(tmp_path, config, imp, "--threshold", "0.25")
    assert code == 0
    summary = summary_of(out)
    assert summary["converged"]
    reference = sim_reference(config)
    assert math.isclose(summary["objective"], reference["objective"], rel_tol=1e-3)
    # the modelled compute time is what the agents report
    rows = [r for r in read_csv(out / "area_iterations.csv") if r["area"] == "1" and r["t_lo_s"]]
    assert rows and min(float(r["t_lo_s"]) for r in rows) >= 0.080


def test_ten_percent_random_loss_on_every_link_converges_with_a_static_threshold(tmp_path: Path) -> None:
    config = write_case(tmp_path)
    imp = write_impairment(tmp_path, '[defaults]\nloss = { kind = "random", p = 0.1 }\n')
    code, out = _run(tmp_path, config, imp, "--threshold", "0.05")
    assert code == 0
    summary = summary_of(out)
    assert summary["converged"]
    assert summary["datagrams_lost_in_network"] > 0  # the downlinks really lost datagrams
    assert sum(a["lost"] for a in summary["areas"]) > 0  # and updates went missing
    reference = sim_reference(config)
    assert math.isclose(summary["objective"], reference["objective"], rel_tol=1e-3)


def test_agent_clock_offset_is_recovered_and_delays_split_right(tmp_path: Path) -> None:
    offset_s, one_way_s = 2.5, 0.020
    config = write_case(tmp_path)
    imp = write_impairment(tmp_path, f"""
[defaults]
downlink = {{ dist = "constant", value_s = {one_way_s} }}
uplink = {{ dist = "constant", value_s = {one_way_s} }}

[areas.2]
clock_offset_s = {offset_s}
""")
    code, out = _run(tmp_path, config, imp, "--policy", "wait-all")
    assert code == 0
    summary = summary_of(out)
    offsets = {a["area"]: a["clock_offset_s"] for a in summary["areas"]}
    rows = read_csv(out / "area_iterations.csv")
    for area, true_offset_s in ((1, 0.0), (2, offset_s), (3, 0.0)):
        # NTP's error bound: half the queueing excess of the lowest-delay exchange the clock filter keeps (its
        # window is the last 16 samples). On a quiet machine that is well under 1 ms; under load the scheduler
        # adds asymmetric delay, and the bound grows with what was measured instead of failing at random.
        kept = [r for r in rows if r["area"] == str(area) and r["outcome"] == "on_time" and r["retransmitted"] == "0"]
        rtts = [float(r["rtt_s"]) for r in kept][-16:]
        excess_s = max(0.0, min(rtts) - 2 * one_way_s)
        assert abs(offsets[area] - true_offset_s) <= 1e-3 + excess_s / 2, (area, offsets[area], excess_s)
    assert count_rows(out / "area_iterations.csv") == AREAS * summary["iterations"]
    for area in ("1", "2", "3"):
        dd = statistics.median(float(r["dd_s"]) for r in rows if r["area"] == area)
        du = statistics.median(float(r["du_s"]) for r in rows if r["area"] == area)
        # without the offset correction area 2 would show dd ~ 2.52 s and du ~ -2.48 s
        assert one_way_s - 0.002 < dd < one_way_s + 0.008, (area, dd)
        assert one_way_s - 0.002 < du < one_way_s + 0.008, (area, du)


def test_duplicated_and_reordered_datagrams_change_nothing_but_the_counters(tmp_path: Path) -> None:
    config = write_case(tmp_path)
    imp = write_impairment(tmp_path, """
[defaults]
downlink = { dist = "uniform", low_s = 0.001, high_s = 0.004 }
uplink = { dist = "uniform", low_s = 0.001, high_s = 0.004 }
duplicate_p = 0.3
reorder = { p = 0.3, extra_s = 0.01 }
""")
    code, out = _run(tmp_path, config, imp, "--policy", "wait-all")
    assert code == 0
    summary = summary_of(out)
    assert summary["drops"].get("duplicate", 0) > 0  # the second copies, refused by the replay window
    reference = sim_reference(config)
    assert summary["iterations"] == reference["iterations"]
    assert math.isclose(summary["objective"], reference["objective"], rel_tol=1e-6)


PAPER_LTE = Path(__file__).resolve().parents[1] / "configs" / "impairments" / "paper-lte.toml"


def test_paper_lte_live_behaves_as_the_simulator(tmp_path: Path) -> None:
    """The shipped paper-lte.toml on the default 5-area case: 0.10 s never converges, 0.30 s does."""
    low = write_case(tmp_path, areas=5, max_iter=20, name="low.toml")
    code, out = _run(tmp_path, low, PAPER_LTE, "--threshold", "0.10", name="thr-0.10")
    summary = summary_of(out)
    assert code == 1 and not summary["converged"] and summary["iterations"] == 20
    slowest = max(summary["areas"], key=lambda a: a["t_lo_mean_s"] or 0.0)
    assert slowest["lu_percent"] == 0.0 and slowest["t_lo_mean_s"] > 0.10  # modelled Pi-like solve time

    high = write_case(tmp_path, areas=5, name="high.toml")
    code, out = _run(tmp_path, high, PAPER_LTE, "--threshold", "0.30", name="thr-0.30")
    summary = summary_of(out)
    assert code == 0 and summary["converged"]
    assert summary["iterations"] <= 60  # about the ideal 43
    assert abs(summary["objective_gap_rel"]) < 2e-3
