"""Process lifecycle of a live run: signals at any moment, agents that leave with their launcher.

Every process is real (``extods run`` through its console-script entry, ``extods-agent``), every
datagram goes over UDP on 127.0.0.1. Times are measured and printed (run with ``-s`` to see them), but
the assertions only use generous bounds, so a loaded machine cannot make these tests fail.
"""

from __future__ import annotations

import concurrent.futures
import json
import os
import random
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from extods.net.launch import ChildProcess, agent_command, spawn
from test_live import AREAS, count_rows, wait_for, write_case, write_impairment

pytestmark = pytest.mark.slow

SEED = 20261215
TRIALS = 16  # SIGINT / SIGTERM alternately, every other pair with SIGINT inherited as ignored (+ one SIGHUP):
# 16 = 4 (signal, SIGINT ignored) combinations x 4 phases, each pair exactly once (see the spec formula below)
EXIT_BOUND_S = 10.0  # the target is 2 s; the assertion leaves room for a loaded machine
# every solve takes 25 ms, so the iterations take a noticeable share of a run
COMPUTE = '[defaults]\ncompute = { dist = "constant", value_s = 0.025 }\n'


def entry_cmd(*args: str) -> list[str]:
    """``extods ARGS`` as the console script runs it (signal handlers first, os._exit at the end)."""
    return [sys.executable, "-c", "import sys; from extods.cli.entry import extods; sys.exit(extods())", *args]


IGNORE_SIGINT = ("import os, signal, sys; signal.signal(signal.SIGINT, signal.SIG_IGN); "
                 "os.execv(sys.argv[1], sys.argv[1:])")


def with_sigint_ignored(cmd: list[str]) -> list[str]:
    """``cmd`` started with SIGINT ignored, as a non-interactive shell starts ``extods run ... &``."""
    return [sys.executable, "-c", IGNORE_SIGINT, *cmd]


def signal_mask(pid: int, field_name: str) -> int:
    """SigCgt / SigIgn of a process (Linux /proc), 0 if it is gone."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith(field_name + ":"):
                return int(line.split()[1], 16)
    except OSError:
        pass
    return 0


def catches(pid: int, sig: int) -> bool:
    return bool(signal_mask(pid, "SigCgt") >> (sig - 1) & 1)


def processes_mentioning(text: str) -> set[int]:
    """PIDs of live (not zombie) processes whose command line contains ``text``."""
    pids = set()
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            if text not in cmdline:
                continue
            state = next((ln for ln in (entry / "status").read_text().splitlines() if ln.startswith("State:")), "")
        except OSError:
            continue
        if "zombie" not in state:
            pids.add(int(entry.name))
    return pids


def alive(pid: int, text: str) -> bool:
    """True if ``pid`` still runs a command line containing ``text`` (a reused pid does not count)."""
    return pid in processes_mentioning(text) if Path(f"/proc/{pid}").exists() else False


def agent_pids_in_log(log: Path) -> set[int]:
    pids: set[int] = set()
    for line in log.read_text(errors="replace").splitlines():
        if "agent pids:" in line:
            pids |= {int(part.split(" pid ")[1]) for part in line.split("agent pids:")[1].split(",")}
    return pids


# The phases of a run and the event that starts each, seen from outside; a moment is a phase plus a random offset
# after its start event (at most the phase's typical length here, so that most moments fall inside the phase).
PHASES = ("start-up", "registration", "iterating", "finishing")
PHASE_SPAN_S = {"start-up": 2.5, "registration": 1.5, "iterating": 1.0, "finishing": 0.8}


def phase_started(phase: str, out: Path, log: str) -> bool:
    if phase == "start-up":
        return True  # the handlers are in
    if phase == "registration":
        return "agent pids:" in log  # the coordinator is bound and the agents are starting
    if phase == "iterating":
        return count_rows(out / "iterations.csv") > 0
    return any((out / "agents").glob("area-*-setpoints.csv"))  # the agents have their final setpoints


@dataclass
class Trial:
    index: int
    sig: int
    sigint_ignored: bool
    target: str  # the phase the moment is drawn in
    offset_s: float  # after the phase's start event
    attempt: int = 1
    rc: int | None = None
    exit_s: float | None = None  # from the signal to the end of the process
    at_s: float | None = None  # when the signal went, seconds after the handlers were in
    phase: str = ""  # where the signal landed, from the results
    agents_seen: set[int] = field(default_factory=set)
    agents_left: set[int] = field(default_factory=set)
    summary: dict | None = None
    log: str = ""


def phase_of(out: Path, log: str, summary: dict | None) -> str:
    if summary is None:
        return "start-up (before the out dir)" if not out.exists() else "start-up (keys written)"
    status = summary.get("status")
    if status == "interrupted":
        if summary.get("iterations", 0) > 0:
            return f"iterating (k={summary['iterations']})"
        return "registration" if "agent pids:" in log else "start-up (binding)"
    return f"finishing ({status})"


def run_trial(trial: Trial, config: Path, imp: Path, root: Path) -> Trial:
    name = f"trial-{trial.index:02d}-{trial.attempt}"
    out = root / name
    cmd = entry_cmd("run", "--config", str(config), "--impairment", str(imp), "--policy", "wait-all",
                    "--out", str(out), "--no-plots")
    if trial.sigint_ignored:
        cmd = with_sigint_ignored(cmd)
    log_path = root / f"{name}.log"
    child = spawn(cmd, name=name, log_path=log_path)
    try:
        # the clock starts once the handlers are in (SIGHUP is the last of the three): a signal before that
        # meets the interpreter's own start-up, where an ignored SIGINT is simply lost
        wait_for(lambda: catches(child.pid, signal.SIGHUP) or child.poll() is not None, 30, "the handlers",
                 children=[child])
        start = time.monotonic()
        if trial.sigint_ignored and child.poll() is None:
            assert catches(child.pid, signal.SIGINT)  # replaced, not left ignored
        fire_at: float | None = None
        scanned = 0.0
        while child.poll() is None:
            if time.monotonic() - scanned > 0.2:  # a second record of the agents, besides the run's log
                trial.agents_seen |= processes_mentioning(str(out / "keys"))
                scanned = time.monotonic()
            if fire_at is None and phase_started(trial.target, out, child.log_text()):
                fire_at = time.monotonic() + trial.offset_s
            if fire_at is not None and time.monotonic() >= fire_at:
                break
            time.sleep(0.01)
        if child.poll() is None:
            sent, sent_wall = time.monotonic(), time.time()
            os.kill(child.pid, trial.sig)
            trial.at_s = sent - start
            trial.rc = child.wait(60)
            trial.exit_s = time.monotonic() - sent
            # on a loaded machine this thread can be preempted between poll() and kill(): a process that ended
            # well in between (its last output written before the signal went) ended before the signal
            if trial.rc == 0 and log_path.stat().st_mtime < sent_wall:
                trial.exit_s = None
        else:
            trial.rc = child.returncode
    finally:
        child.stop(grace_s=1.0)
    trial.log = log_path.read_text(errors="replace")
    trial.agents_seen |= agent_pids_in_log(log_path)
    trial.agents_left = {pid for pid in trial.agents_seen if alive(pid, str(out))}
    trial.agents_left |= processes_mentioning(str(out / "keys"))
    if (out / "summary.json").exists():
        trial.summary = json.loads((out / "summary.json").read_text(encoding="utf-8"))
    trial.phase = phase_of(out, trial.log, trial.summary)
    if (out / "keys").exists():  # the run got far enough to write into its out dir: its summary is there
        assert trial.summary is not None, trial.log
    assert not list(out.glob("*.tmp")) if out.exists() else True
    return trial


def test_signals_at_random_moments_end_the_run_in_order(tmp_path: Path) -> None:
    config = write_case(tmp_path)
    imp = write_impairment(tmp_path, COMPUTE)
    rng = random.Random(SEED)
    # (signal, SIGINT ignored) cycles through its four combinations and the phase shifts by one every four trials,
    # so that each combination meets each phase exactly once in TRIALS = 16; one SIGHUP trial on top
    specs = [((signal.SIGINT, signal.SIGTERM)[i % 2], (i // 2) % 2 == 1, PHASES[(i + i // 4) % 4])
             for i in range(TRIALS)]
    specs.append((signal.SIGHUP, True, PHASES[rng.randrange(4)]))
    trials = [Trial(i, sig, ignored, phase, rng.uniform(0.0, PHASE_SPAN_S[phase]))
              for i, (sig, ignored, phase) in enumerate(specs)]

    def attempt(trial: Trial) -> Trial:
        # a run can be over before its moment comes (a quick finish): then it must have ended well, and the same
        # phase is tried again with half the offset, so that every trial does meet a running process
        while True:
            run_trial(trial, config, imp, tmp_path)
            if trial.exit_s is not None or trial.attempt == 4:
                return trial
            assert trial.rc == 0, trial.log
            trial = Trial(trial.index, trial.sig, trial.sigint_ignored, trial.target, trial.offset_s / 2,
                          trial.attempt + 1)

    with concurrent.futures.ThreadPoolExecutor(max_workers=2) as pool:
        done = list(pool.map(attempt, trials))

    print(f"\nsignal trials (seed {SEED}; moment = phase start + offset; exit time = signal to process end):")
    for t in done:
        ign = " (SIGINT inherited ignored)" if t.sigint_ignored else ""
        at = f"{t.at_s:5.2f} s" if t.at_s is not None else "  -   "
        exit_txt = f"exit after {t.exit_s:.3f} s" if t.exit_s is not None else "ended before the signal"
        print(f"  #{t.index:2d} {signal.Signals(t.sig).name:7s}{ign:28s} {t.target:12s} +{t.offset_s:.2f} s "
              f"(attempt {t.attempt}) at {at}: rc {t.rc}, {exit_txt}, landed in {t.phase}, "
              f"{len(t.agents_seen)} agent pids")
    measured = [t.exit_s for t in done if t.exit_s is not None]
    print(f"  max time to exit {max(measured):.3f} s, median {sorted(measured)[len(measured) // 2]:.3f} s, "
          f"over {len(measured)} signalled runs; exit codes {sorted({t.rc for t in done})}")

    for t in done:
        what = f"trial {t.index} ({signal.Signals(t.sig).name}, {t.target} + {t.offset_s:.2f} s, {t.phase}):\n" \
               f"{t.log[-2000:]}"
        assert t.exit_s is not None, what  # four attempts, each with a shorter offset: the signal met the run
        assert t.rc == 128 + t.sig, what
        assert t.exit_s <= EXIT_BOUND_S, what
        assert not t.agents_left, what
        assert "Traceback" not in t.log, what
        if t.summary is not None:
            assert t.summary["status"] in ("interrupted", "converged"), what
            if t.summary["status"] == "interrupted":
                assert not t.summary["converged"] and t.summary["iterations"] >= 0
                assert signal.Signals(t.sig).name in t.summary["message"]
                if t.summary["iterations"]:
                    out = tmp_path / f"trial-{t.index:02d}-{t.attempt}"
                    assert count_rows(out / "iterations.csv") >= t.summary["iterations"]


def test_agents_leave_when_their_launcher_is_killed(tmp_path: Path) -> None:
    """SIGKILL to ``extods run``: nothing can clean up, yet every agent exits (parent-death signal)."""
    config = write_case(tmp_path)
    imp = write_impairment(tmp_path, '[defaults]\ncompute = { dist = "constant", value_s = 0.05 }\n')
    out = tmp_path / "out"
    run = spawn(entry_cmd("run", "--config", str(config), "--threshold", "0.01", "--impairment", str(imp),
                          "--out", str(out), "--no-plots"), name="extods-run", log_path=tmp_path / "run.log")
    try:
        wait_for(lambda: count_rows(out / "iterations.csv") >= 3, 60, "the run to iterate", children=[run])
        pids = agent_pids_in_log(tmp_path / "run.log")
        assert len(pids) == AREAS
        os.kill(run.pid, signal.SIGKILL)
        assert run.wait(10) == -signal.SIGKILL
    finally:
        run.stop()
    killed_at = time.monotonic()
    wait_for(lambda: not any(alive(pid, str(out)) for pid in pids), 20, "the agents to leave")
    print(f"\nagents gone {time.monotonic() - killed_at:.3f} s after SIGKILL to their launcher")
    for a in range(1, AREAS + 1):
        text = (out / "logs" / f"agent-{a}.log").read_text()
        assert "exiting (SIGTERM)" in text or "exiting (launcher gone)" in text, text


def test_agent_whose_launcher_is_already_gone_exits(tmp_path: Path) -> None:
    from extods.wire.keys import make_key, save_key

    save_key(tmp_path / "k.key", make_key())
    gone = subprocess.Popen([sys.executable, "-c", "pass"])
    gone.wait()
    cmd = agent_command(1, "127.0.0.1:9", tmp_path / "k.key", exit_with_parent=False)
    res = subprocess.run([*cmd, "--exit-with-parent", str(gone.pid)], capture_output=True, text=True, timeout=60,
                         check=False)
    assert res.returncode == 1 and f"launcher (pid {gone.pid}) is gone" in res.stderr


def test_agent_with_no_answer_says_so(tmp_path: Path) -> None:
    """A silent address, then a coordinator with another key: the agent logs 'no answer', once per interval."""
    from extods.wire.keys import make_key, save_key

    save_key(tmp_path / "k.key", make_key())
    silent = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    silent.bind(("127.0.0.1", 0))
    port = silent.getsockname()[1]
    children: list[ChildProcess] = []
    try:
        cmd = agent_command(1, f"127.0.0.1:{port}", tmp_path / "k.key", hello_interval_s=0.1, no_answer_log_s=1.0)
        started = time.monotonic()
        agent = spawn([*cmd, "--quiet"], name="agent", log_path=tmp_path / "agent.log")
        children.append(agent)
        needle = f"no answer from 127.0.0.1:{port} after "
        wait_for(lambda: agent.log_text().count(needle) >= 2, 60, "two 'no answer' lines", children=children)
        elapsed_s = time.monotonic() - started
        silent.settimeout(5)
        assert silent.recv(2048)  # it does say Hello
        lines = [ln for ln in agent.log_text().splitlines() if needle in ln]
        assert all(ln.endswith("Hellos sent") and "(wrong key or address?)" in ln for ln in lines)
        waited = [int(ln.split(" after ")[1].split(" s ")[0]) for ln in lines]
        hellos = [int(ln.rsplit("; ", 1)[1].split()[0]) for ln in lines]
        assert waited[0] >= 1 and waited[1] >= 2 and hellos[1] > hellos[0]
        assert len(lines) <= elapsed_s / 1.0 + 1  # once per interval, not once per Hello (ten a second here)
        assert agent.stop(2.0) == 0
    finally:
        silent.close()
        for c in children:
            c.stop(1.0)

    # a real coordinator that holds another key for area 1: it drops every Hello, the agent hears nothing
    from test_live import Live

    config = write_case(tmp_path, register_timeout_s=30.0)
    live = Live(tmp_path)
    try:
        live.make_keys(config)
        coordinator, cport = live.coordinator(config, tmp_path / "out")
        cmd = agent_command(1, f"127.0.0.1:{cport}", tmp_path / "k.key", hello_interval_s=0.1, no_answer_log_s=1.0)
        agent = spawn(cmd, name="agent-wrong-key", log_path=tmp_path / "agent-wrong-key.log")
        live.children.append(agent)
        wait_for(lambda: f"no answer from 127.0.0.1:{cport} after" in agent.log_text(), 60, "'no answer'",
                 children=[agent, coordinator])
        assert "registered with" not in agent.log_text()
    finally:
        live.close()


def test_areas_must_be_at_least_one_and_keys_has_limits(tmp_path: Path) -> None:
    config = write_case(tmp_path)

    def run(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run(entry_cmd(*args), capture_output=True, text=True, timeout=120, check=False)

    for cmd in (["sim", "--config", str(config), "--out", str(tmp_path / "s")],
                ["run", "--config", str(config), "--out", str(tmp_path / "r")],
                ["partition", "--config", str(config)],
                ["keys", "--config", str(config), "--out", str(tmp_path / "k")]):
        res = run(*cmd, "--areas", "0")
        assert res.returncode == 2 and "--areas" in res.stderr and "must be >= 1" in res.stderr, res.stderr
    res = run("keys", "--config", str(config), "--areas", "100000", "--out", str(tmp_path / "k"))
    assert res.returncode == 2 and "at most 65535 areas" in res.stderr and len(res.stderr.strip().splitlines()) == 1
    res = run("keys", "--config", str(config), "--areas", "1000", "--out", str(tmp_path / "k"))
    assert res.returncode == 2 and "buses, so at most" in res.stderr and len(res.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "k").exists()  # nothing written


def _one_loop_run(tmp_path: Path, out: Path, impairment_text: str | None = None) -> dict:
    """Coordinator and agents on one event loop in this process (a quick, complete live run)."""
    import asyncio

    from extods.case.config import load_config
    from extods.case.prepared import prepare_case
    from extods.impairment import load_impairment
    from extods.net.agent import LiveAgent
    from extods.policy import make_policy
    from extods.runtime.live_run import run_coordinator
    from extods.wire.keys import make_key

    case = prepare_case(load_config(write_case(tmp_path)))
    keys = {a: make_key() for a in case.payloads}
    imp = load_impairment(write_impairment(tmp_path, impairment_text)) if impairment_text else None

    async def main() -> dict:
        tasks: list[asyncio.Task[str]] = []

        def start_agents(node) -> None:
            for a in sorted(keys):
                agent = LiveAgent(a, keys[a], node.address, log_fn=lambda line: None, seed=a)
                tasks.append(asyncio.get_running_loop().create_task(agent.run()))

        try:
            return await asyncio.wait_for(run_coordinator(case, make_policy("wait-all"), keys, out_dir=out,
                                                          impairment=imp, seed=1, on_listening=start_agents), 120)
        finally:
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)

    return asyncio.run(main())


def test_agents_drop_counters_reach_the_summary(tmp_path: Path) -> None:
    # every datagram to the agents arrives twice: each agent's replay window drops the second copies
    summary = _one_loop_run(tmp_path, tmp_path / "out", "[defaults]\nduplicate_p = 0.5\n")
    assert summary["converged"]
    written = json.loads((tmp_path / "out" / "summary.json").read_text(encoding="utf-8"))
    assert set(written["agent_drops"]) == {str(a) for a in range(1, AREAS + 1)}
    for drops in written["agent_drops"].values():
        assert drops.get("duplicate", 0) > 0, written["agent_drops"]


def test_a_summary_that_cannot_be_written_is_named_and_leaves_no_tmp(tmp_path: Path) -> None:
    from extods.runtime.live_run import LiveRunError

    out = tmp_path / "out"
    (out / "summary.json").mkdir(parents=True)  # a directory where the file should go
    with pytest.raises(LiveRunError, match=r"cannot write .*summary\.json: Is a directory"):
        _one_loop_run(tmp_path, out)
    assert not list(out.glob("*.tmp"))
    assert count_rows(out / "iterations.csv") > 0  # what was written during the run stays


def test_os_errors_name_what_failed(tmp_path: Path) -> None:
    from test_live import coordinator_cmd

    config = write_case(tmp_path)
    keys = tmp_path / "keys"
    res = subprocess.run(entry_cmd("keys", "--config", str(config), "--out", str(keys)), capture_output=True,
                         text=True, timeout=120, check=False)
    assert res.returncode == 0, res.stderr
    # an address of no interface here (TEST-NET-1)
    res = subprocess.run(coordinator_cmd("--config", str(config), "--key-dir", str(keys), "--host", "192.0.2.1",
                                         "--port", "0", "--out", str(tmp_path / "c")),
                         capture_output=True, text=True, timeout=120, check=False)
    assert res.returncode == 2 and "cannot listen on udp 192.0.2.1:0" in res.stderr, res.stderr
    assert "Traceback" not in res.stderr
    # --out is a file: refused before anything is started (keys, sockets, agents)
    blocker = tmp_path / "file"
    blocker.write_text("x")
    res = subprocess.run(entry_cmd("run", "--config", str(config), "--out", str(blocker), "--no-plots"),
                         capture_output=True, text=True, timeout=120, check=False)
    assert res.returncode == 2 and f"--out {blocker}: not a folder" in res.stderr, res.stderr
    assert "listen" not in res.stderr and len(res.stderr.strip().splitlines()) == 1, res.stderr


def test_coordinator_ends_in_order_on_a_signal(tmp_path: Path) -> None:
    """``extods-coordinator`` with SIGINT inherited as ignored, then Ctrl-C: the agents are told and leave, the
    summary says why (SIGTERM and SIGHUP take the same path: the trials of ``extods run`` above cover them)."""
    sig = signal.SIGINT
    from test_live import Live, listening_port

    config = write_case(tmp_path)
    imp = write_impairment(tmp_path, '[defaults]\ncompute = { dist = "constant", value_s = 0.05 }\n')
    live = Live(tmp_path)
    try:
        live.make_keys(config)
        out = tmp_path / "out"
        cmd = [sys.executable, "-c", "import sys; from extods.cli.entry import coordinator; sys.exit(coordinator())",
               "--config", str(config), "--key-dir", str(live.keys), "--out", str(out), "--port", "0",
               "--threshold", "0.01", "--impairment", str(imp)]
        coordinator = spawn(with_sigint_ignored(cmd), name="coordinator", log_path=tmp_path / "coordinator.log")
        live.children.append(coordinator)
        port = listening_port(coordinator)
        agents = [live.agent(a, port, impairment=imp) for a in range(1, AREAS + 1)]
        wait_for(lambda: count_rows(out / "iterations.csv") >= 3, 60, "the run to iterate", children=live.children)
        sent = time.monotonic()
        os.kill(coordinator.pid, sig)
        assert coordinator.wait(60) == 128 + sig, coordinator.log_text()
        print(f"\nextods-coordinator exited {time.monotonic() - sent:.3f} s after {signal.Signals(sig).name}")
        summary = json.loads((out / "summary.json").read_text(encoding="utf-8"))
        assert summary["status"] == "interrupted" and not summary["converged"]
        assert summary["iterations"] >= 3 and signal.Signals(sig).name in summary["message"]
        assert count_rows(out / "iterations.csv") >= summary["iterations"]
        for agent in agents:  # told by the coordinator: they leave by themselves
            assert agent.wait(30) == 0, agent.log_text()
            assert "exiting (shutdown: interrupted)" in agent.log_text()
        assert "Traceback" not in coordinator.log_text()
    finally:
        live.close()


def test_agent_os_errors_name_what_failed(tmp_path: Path) -> None:
    from extods.net.agent import CsvSetpointHook
    from extods.protocol.events import ApplySetpoints
    from extods.wire.keys import make_key, save_key

    save_key(tmp_path / "k.key", make_key())
    cmd = agent_command(1, "no-such-host.invalid:47800", tmp_path / "k.key", exit_with_parent=False)
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=60, check=False)
    assert res.returncode == 2 and "Traceback" not in res.stderr
    assert "cannot resolve the coordinator's address no-such-host.invalid:47800" in res.stderr, res.stderr
    # the setpoints file cannot be written (its folder is a file): the error names it, no .tmp stays
    (tmp_path / "blocker").write_text("x")
    hook = CsvSetpointHook(tmp_path / "blocker" / "setpoints.csv", log_fn=lambda line: None)
    with pytest.raises(OSError, match=r"cannot write .*blocker/setpoints\.csv"):
        hook(1, ApplySetpoints(converged=True, setpoints=(("pv1", "a", 1.0, 0.0),)))
    hook = CsvSetpointHook(tmp_path / "setpoints.csv", log_fn=lambda line: None)
    (tmp_path / "setpoints.csv").mkdir()  # a folder where the file should go: os.replace fails
    with pytest.raises(OSError, match=r"cannot write .*setpoints\.csv"):
        hook(1, ApplySetpoints(converged=True, setpoints=(("pv1", "a", 1.0, 0.0),)))
    assert not list(tmp_path.glob("*.tmp"))


SIGNALS_UNIT = r"""
import asyncio, os, signal, sys
from extods.cli import signals

signal.signal(signal.SIGINT, signal.SIG_IGN)  # as inherited by `extods run ... &`
signals.install()
assert signal.getsignal(signal.SIGINT) is not signal.SIG_IGN
try:  # outside a run: raised where the main thread is
    os.kill(os.getpid(), signal.SIGINT)
    for _ in range(1000):
        pass
    raise SystemExit("not interrupted")
except signals.Interrupted as exc:
    assert exc.exit_code == 130 and str(exc) == "SIGINT"
os.kill(os.getpid(), signal.SIGTERM)  # a second signal during the clean-up: recorded, never raised
assert signals.received() == signal.SIGINT and signals.exit_code() == 130

signals.restore({s: signal.SIG_DFL for s in signals.HANDLED})
signals.install()  # a new command: forgets the old signal
assert signals.received() is None
calls = []

async def main():
    loop = asyncio.get_running_loop()
    with signals.forward_to(loop, calls.append):
        os.kill(os.getpid(), signal.SIGHUP)  # during a run: handed to the loop
        await asyncio.sleep(0.05)

asyncio.run(main())
assert calls == ["SIGHUP"] and signals.exit_code() == 129, calls
print("OK")
"""


def test_signal_handling_outside_and_inside_a_run() -> None:
    res = subprocess.run([sys.executable, "-c", SIGNALS_UNIT], capture_output=True, text=True, timeout=60,
                         check=False)
    assert res.returncode == 0 and res.stdout.strip() == "OK", res.stdout + res.stderr


def test_parent_check_is_the_fallback_when_no_death_signal_comes() -> None:
    """The once-a-second check (for a platform without PR_SET_PDEATHSIG): it stops the agent when its launcher
    is not its parent any more, and never while it is."""
    import asyncio

    from extods.cli.agent import _watch_parent
    from extods.net.launch import set_parent_death_signal

    class Agent:
        reason: str | None = None

        def stop(self, reason: str) -> None:
            self.reason = reason

    gone = Agent()
    asyncio.run(asyncio.wait_for(_watch_parent(gone, os.getpid()), 30))  # this process is not its own parent
    assert gone.reason == "launcher gone"
    there = Agent()
    with pytest.raises(TimeoutError):
        asyncio.run(asyncio.wait_for(_watch_parent(there, os.getppid()), 1.5))
    assert there.reason is None
    if sys.platform.startswith("linux"):
        assert set_parent_death_signal(0)  # prctl is there (0 clears the setting of this test process again)


LAUNCHER = r"""
import os, subprocess, sys, time
log = open(sys.argv[1], "wb")
run = subprocess.Popen([sys.executable, "-c", "import sys; from extods.cli.entry import extods; sys.exit(extods())",
                        *sys.argv[2:], "--exit-with-parent", str(os.getpid())], stdout=log, stderr=subprocess.STDOUT)
print(run.pid, flush=True)
time.sleep(600)
"""


def test_a_run_started_with_exit_with_parent_ends_in_order_when_its_launcher_is_killed(tmp_path: Path) -> None:
    """What a sweep does for each live run: SIGKILL to the sweep, and the run still ends in order."""
    config = write_case(tmp_path)
    imp = write_impairment(tmp_path, '[defaults]\ncompute = { dist = "constant", value_s = 0.05 }\n')
    out = tmp_path / "out"
    launcher = spawn([sys.executable, "-c", LAUNCHER, str(tmp_path / "run.log"), "run", "--config", str(config),
                      "--threshold", "0.01", "--impairment", str(imp), "--out", str(out), "--no-plots"],
                     name="launcher", log_path=tmp_path / "launcher.log")
    try:
        wait_for(lambda: count_rows(out / "iterations.csv") >= 3, 60, "the run to iterate", children=[launcher])
        run_pid = int(launcher.log_text().split()[0])
        assert alive(run_pid, str(out))
        os.kill(launcher.pid, signal.SIGKILL)  # the launcher alone (not its group): the run gets SIGTERM from the
        assert launcher.wait(10) == -signal.SIGKILL  # kernel, its parent-death signal
    finally:
        launcher.stop(1.0)
    wait_for(lambda: not processes_mentioning(str(out)), 30, "the run and its agents to end")
    summary = json.loads((out / "summary.json").read_text(encoding="utf-8"))
    assert summary["status"] == "interrupted" and "SIGTERM" in summary["message"], summary["message"]
    assert "Traceback" not in (tmp_path / "run.log").read_text()


_SIGNAL_IN_AN_IMPORT = """
import os, signal
from extods.cli import entry, signals

def load():
    def main():
        try:  # what a compiled module does with an exception raised in its initialisation
            os.kill(os.getpid(), signal.SIGTERM)
        except signals.Interrupted as exc:
            raise ImportError("initialization failed") from exc
        return 0
    return main

entry._run("probe", load)
"""


def test_a_signal_turned_into_an_import_error_still_exits_as_the_signal() -> None:
    """A SIGTERM that lands while a C extension initialises surfaces as its ImportError: still 143, no traceback."""
    proc = subprocess.run(
        [sys.executable, "-c", _SIGNAL_IN_AN_IMPORT], capture_output=True, text=True, timeout=60, check=False
    )
    assert proc.returncode == 128 + signal.SIGTERM, proc.stderr
    assert "Traceback" not in proc.stderr
    assert "interrupted (SIGTERM)" in proc.stderr
