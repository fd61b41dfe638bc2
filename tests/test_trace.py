"""``extods trace``: a live run's network recorded and replayed in the simulator (impairment ``kind = "trace"``).

The round trip of issue 21 item 4: a wait-all and a static-threshold run of ``extods run`` (real agent
processes, UDP on 127.0.0.1, user-space impairment, 5 areas) are turned into trace files; ``extods sim``
with the same policy on the trace gives the same iterations, per-area LU within one iteration and a
total time within 10 %.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from extods.cli.main import main
from extods.impairment import load_impairment
from extods.impairment.trace import trace_from_run, write_trace_toml
from test_live import extods, read_csv, run_cmd, summary_of, write_case, write_impairment

AREAS = 5
# a few ms each way; area 1's uplink takes either 4 or 300 ms, so a 150 ms threshold leaves about half of its
# updates late, each more than 100 ms clear of the threshold (D about 16..22 ms or 312..318 ms), and the agent is
# never still busy when the next broadcast comes (a late update is late on the wire, not in the solver). The trace
# does not record how long an agent waited for the CPU around its solve (hold), so only margins that host noise
# cannot cross make the replay decide every update as the live run did: with a 45 ms threshold and a 20..60 ms
# solve, an update near the threshold flipped now and then, and under load a hold of a few ms did too.
NETWORK = """
[defaults]
downlink = { dist = "uniform", low_s = 0.002, high_s = 0.008 }
uplink = { dist = "uniform", low_s = 0.002, high_s = 0.008 }
compute = { dist = "constant", value_s = 0.010 }

[areas.1]
uplink = { dist = "empirical", samples_s = [0.004, 0.300] }
"""


def on_time_per_area(run: Path) -> dict[int, int]:
    """LU per area: its on-time updates, from area_iterations.csv."""
    counts: dict[int, int] = {}
    for r in read_csv(run / "area_iterations.csv"):
        counts[int(r["area"])] = counts.get(int(r["area"]), 0) + (r["outcome"] == "on_time")
    return counts


def live_then_replay(tmp_path: Path, *policy: str) -> tuple[Path, Path]:
    config = write_case(tmp_path, areas=AREAS, max_iter=40)
    imp = write_impairment(tmp_path, NETWORK)
    live_out = tmp_path / "live"
    res = run_cmd(extods("run", "--config", str(config), *policy, "--impairment", str(imp), "--out", str(live_out),
                         "--quiet", "--no-plots"))
    assert "Traceback" not in res.stderr and res.returncode in (0, 1), res.stderr
    trace = tmp_path / "trace.toml"
    assert main(["trace", str(live_out), "-o", str(trace)]) == 0
    sim_out = tmp_path / "sim"
    assert main(["sim", "--config", str(config), *policy, "--impairment", str(trace), "--out", str(sim_out),
                 "--quiet"]) in (0, 1)
    return live_out, sim_out


@pytest.mark.slow
@pytest.mark.parametrize("policy", [("--policy", "wait-all"), ("--threshold", "0.15")], ids=["wait-all", "static"])
def test_a_live_run_replayed_from_its_own_trace_gives_the_same_run(tmp_path: Path, policy: tuple[str, ...]) -> None:
    live_out, sim_out = live_then_replay(tmp_path, *policy)
    live, sim = summary_of(live_out), summary_of(sim_out)
    assert live["iterations"] > 1
    assert sim["iterations"] == live["iterations"], (live["status"], sim["status"])
    assert sim["converged"] == live["converged"]
    lu_live, lu_sim = on_time_per_area(live_out), on_time_per_area(sim_out)
    assert sorted(lu_sim) == list(range(1, AREAS + 1))
    assert all(abs(lu_sim[a] - lu_live[a]) <= 1 for a in lu_live), (lu_live, lu_sim)
    assert math.isclose(sim["total_time_s"], live["total_time_s"], rel_tol=0.10), (live["total_time_s"],
                                                                                   sim["total_time_s"])
    assert sim["impairment"]["kind"] == "trace"
    if policy[0] == "--threshold":  # the case this run was made for: area 1 was late some of the time
        assert 0 < lu_live[1] < live["iterations"]


def write_rows(run: Path, rows: list[tuple]) -> None:
    run.mkdir()
    lines = ["k,area,dd_s,du_s,rtt_s,t_lo_s,d_s,on_time,outcome,retransmitted"]
    for k, area, dd, du, t_lo, outcome in rows:
        rtt = "" if outcome == "lost" else dd + du
        cells = ("", "", "", "") if outcome == "lost" else (dd, du, rtt, t_lo)
        lines.append(f"{k},{area},{cells[0]},{cells[1]},{cells[2]},{cells[3]},,1,{outcome},0")
    (run / "area_iterations.csv").write_text("\n".join(lines) + "\n", encoding="utf-8")
    (run / "summary.json").write_text(json.dumps({"clock_source": "estimated"}), encoding="utf-8")


@pytest.mark.parametrize("end", ["cycle", "stop"])
def test_a_trace_replays_sample_by_sample_then_cycles_or_stops(tmp_path: Path, end: str) -> None:
    run = tmp_path / "run"
    # rows out of order (a late row comes after later iterations'), iteration 2 of area 1 lost
    write_rows(run, [(0, 1, 0.01, 0.02, 0.05, "on_time"), (1, 1, 0.03, 0.04, 0.06, "late"),
                     (0, 2, 0.001, 0.002, 0.003, "on_time"), (2, 1, 0, 0, 0, "lost"),
                     (1, 2, 0.004, 0.005, 0.006, "on_time"), (2, 2, 0.007, 0.008, 0.009, "on_time")])
    path = tmp_path / "trace.toml"
    data = trace_from_run(run, end=end)
    assert data["clock_source"] == "estimated" and data["areas"][1]["lost"] == [False, False, True]
    write_trace_toml(path, data)
    imp = load_impairment(path)
    rng = np.random.default_rng(0)
    down, up = imp.link(1, "downlink"), imp.link(1, "uplink")
    assert [down.transmit(0.0, rng, k) for k in range(3)] == [[0.01], [0.03], []]
    assert [up.transmit(0.0, rng, k) for k in range(2)] == [[0.02], [0.04]]
    assert [imp.compute_sample_s(1, k, rng) for k in range(2)] == [0.05, 0.06]
    assert imp.link(2, "uplink").transmit(0.0, rng, 5) == ([0.008] if end == "cycle" else [])  # sample 5 mod 3 = 2
    assert down.transmit(0.0, rng, 3) == ([0.01] if end == "cycle" else [])
    other = down.transmit(0.0, rng)  # a datagram outside the iterations: one of the recorded delays, never lost
    assert len(other) == 1 and other[0] in (0.01, 0.03)
    scaled = imp.scaled(2.0, 0.5)
    assert scaled.link(1, "downlink").transmit(0.0, rng, 1) == [0.06]
    assert scaled.compute_sample_s(1, 0, rng) == 0.025


def test_trace_refuses_a_folder_without_records_and_a_bad_file_in_one_line(tmp_path: Path, capsys) -> None:
    assert main(["trace", str(tmp_path), "-o", str(tmp_path / "t.toml")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "area_iterations.csv: cannot read" in err[0]
    assert not (tmp_path / "t.toml").exists()
    bad = write_impairment(tmp_path, 'kind = "trace"\n[areas.1]\ndd_s = [0.1]\ndu_s = [0.1, 0.2]\n'
                                      't_lo_s = [0.1]\nlost = [false]\n', name="bad.toml")
    with pytest.raises(ValueError, match=r"bad.toml: areas.1: du_s has 2 samples, lost has 1"):
        load_impairment(bad)


def test_a_sweep_runs_on_a_trace(tmp_path: Path) -> None:
    """``extods sweep --impairment trace.toml``: every threshold of the sweep meets the same recorded network."""
    run = tmp_path / "run"
    rng = np.random.default_rng(3)
    write_rows(run, [(k, a, float(rng.uniform(0.002, 0.01)), float(rng.uniform(0.002, 0.01)),
                      float(rng.uniform(0.01, 0.05 if a == 1 else 0.02)), "on_time")
                     for k in range(12) for a in range(1, AREAS + 1)])
    trace = tmp_path / "trace.toml"
    assert main(["trace", str(run), "-o", str(trace)]) == 0
    config = write_case(tmp_path, areas=AREAS)
    out = tmp_path / "sweep"
    assert main(["sweep", "--config", str(config), "--impairment", str(trace), "--thresholds", "0.03,0.2",
                 "--reps", "1", "--max-iter", "12", "--no-baseline", "--out", str(out), "--quiet",
                 "--no-plots"]) in (0, 1)
    rows = read_csv(out / "sweep.csv")
    assert [r["threshold_s"] for r in rows] == ["0.030", "0.200"]
    # at 30 ms area 1 (Tlo up to 50 ms) misses some iterations; at 200 ms none
    assert float(rows[0]["lu_percent_area1"]) < 100.0 == float(rows[1]["lu_percent_area1"])
