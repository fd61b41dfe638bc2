"""TEST-ONLY: an ``extods-agent`` whose solve output lies: an insider that holds a valid key.

Never installed and not part of any command: tests/test_adversary.py runs it as a real process in
place of ``python -m extods.cli.agent``. It patches ``AgentMachine.solve_finished`` (what the agent
reports after each solve), then runs the real agent CLI with the rest of its arguments.

    python tests/insider_agent.py LIE[:K1-K2] <extods-agent arguments>

LIE is ``bias`` (gamma + 0.01), ``objective`` (objective + 1), ``setpoints`` (every PV setpoint 1e9 kW),
``huge`` (gamma 1e300), ``subtol`` (gamma + 9e-5 on every shared entry and every PV p and q 1.9 % of its
phase's rating off: under the audit's old fixed tolerances) or ``iteration`` (the update's header claims
iteration k + 1000); with ``:K1-K2`` it lies only in iterations K1..K2 and is honest otherwise.

``measure:HOW:FILE`` lies in its Measurements instead (continuous operation, with ``--profile``): it adds
the loads of FILE (a JSON map of load name -> nominal kW per leg: the other areas' loads, which the feeder
file tells anyone) at ``x1.5``/``x10`` their nominal kW, or ``-1000``/``1e300`` kW per leg (HOW).
"""

from __future__ import annotations

import sys
from dataclasses import replace

import numpy as np

from extods.area.worker import AreaWorker
from extods.cli import agent as agent_cli
from extods.protocol.agent import AgentMachine
from extods.protocol.events import Send
from extods.wire.messages import LocalUpdate

LIES = ("bias", "objective", "setpoints", "huge", "subtol", "iteration")


def install_measurement_lie(how: str, names_file: str) -> None:
    """Every Measurement also names the loads of ``names_file`` with a false value (module docstring)."""
    import json

    import msgpack

    from extods.operation import measure

    with open(names_file, encoding="utf-8") as f:
        others = json.load(f)
    honest = measure.CsvMeasurement.__call__

    def lying(self, feeder, period, t_start_unix, period_s):
        data = honest(self, feeder, period, t_start_unix, period_s)
        body = msgpack.unpackb(data) if data else {}
        kw = body.setdefault("load_kw", {})
        for name, legs in others.items():
            if how.startswith("x"):
                kw[name] = [float(how[1:]) * x for x in legs]
            else:
                kw[name] = [float(how)] * len(legs)
        return msgpack.packb(body, use_bin_type=True)

    measure.CsvMeasurement.__call__ = lying  # type: ignore[method-assign]
    print(f"insider_agent (TEST-ONLY): measurements lie: {len(others)} other loads at {how}", flush=True)


def install(spec: str) -> None:
    if spec.startswith("measure:"):
        _, how, names_file = spec.split(":", 2)
        install_measurement_lie(how, names_file)
        return
    lie, _, window = spec.partition(":")
    if lie not in LIES:
        raise SystemExit(f"insider_agent: unknown lie {lie!r}; one of {', '.join(LIES)}")
    first, last = (int(x) for x in window.split("-")) if window else (0, 1 << 62)
    honest = AgentMachine.solve_finished

    def solve_finished(self, now, *, gamma, objective, status, t_lo_s, pv=None):
        k = self._solving.iteration if self._solving is not None else -1
        if first <= k <= last:
            if lie == "bias":
                gamma = np.asarray(gamma, dtype=float) + 0.01
            elif lie == "objective":
                objective = float(objective) + 1.0
            elif lie == "setpoints" and pv is not None:
                pv = np.full(len(pv), 1e9)
            elif lie == "huge":
                gamma = np.full(len(gamma), 1e300)
        out = honest(self, now, gamma=gamma, objective=objective, status=status, t_lo_s=t_lo_s, pv=pv)
        return wrong_header(out) if lie == "iteration" else out

    def wrong_header(actions):
        """Every LocalUpdate of the lying window sent with iteration + 1000 in its header."""
        return [replace(a, iteration=a.iteration + 1000, message=replace(a.message, iteration=a.iteration + 1000))
                if isinstance(a, Send) and isinstance(a.message, LocalUpdate) and first <= a.iteration <= last
                else a for a in actions]

    if lie == "iteration":  # the answers to a repeated broadcast lie the same way
        honest_broadcast = AgentMachine._on_broadcast

        def on_broadcast(self, now, msg):
            return wrong_header(honest_broadcast(self, now, msg))

        AgentMachine._on_broadcast = on_broadcast  # type: ignore[method-assign]

    AgentMachine.solve_finished = solve_finished  # type: ignore[method-assign]
    if lie == "subtol":  # in the worker, which knows the ratings (the soc cones' s); every iteration
        honest_solve = AreaWorker.solve

        def solve(self, tau, lam, rho=None):
            out = honest_solve(self, tau, lam, rho)
            if not out.solution.ok or self.config is None:
                return out
            qp = self.config.payload.qp
            rating = np.asarray(qp.soc_s, dtype=float) * qp.s_base_kw
            pv = out.pv + 0.019 * np.concatenate([rating, rating]) if len(out.pv) else out.pv
            return replace(out, solution=replace(out.solution, gamma=np.asarray(out.solution.gamma) + 9e-5), pv=pv)

        AreaWorker.solve = solve  # type: ignore[method-assign]
    print(f"insider_agent (TEST-ONLY): lying '{lie}' in iterations {first}..{last}", flush=True)


if __name__ == "__main__":
    install(sys.argv[1])
    sys.exit(agent_cli.main(sys.argv[2:]))
