"""TEST-ONLY: an ``extods-agent`` whose solve output lies: an insider that holds a valid key.

Never installed and not part of any command: tests/test_adversary.py runs it as a real process in
place of ``python -m extods.cli.agent``. It patches ``AgentMachine.solve_finished`` (what the agent
reports after each solve), then runs the real agent CLI with the rest of its arguments.

    python tests/insider_agent.py LIE[:K1-K2] <extods-agent arguments>

LIE is ``bias`` (gamma + 0.01), ``objective`` (objective + 1), ``setpoints`` (every PV setpoint 1e9 kW),
``huge`` (gamma 1e300), ``subtol`` (gamma + 9e-5 on every shared entry and every PV p and q 1.9 % of its
phase's rating off: under the audit's old fixed tolerances) or ``iteration`` (the update's header claims
iteration k + 1000); with ``:K1-K2`` it lies only in iterations K1..K2 and is honest otherwise.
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


def install(spec: str) -> None:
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
        if lie == "iteration" and first <= k <= last:
            out = [replace(a, iteration=a.iteration + 1000, message=replace(a.message, iteration=a.iteration + 1000))
                   if isinstance(a, Send) and isinstance(a.message, LocalUpdate) else a for a in out]
        return out

    AgentMachine.solve_finished = solve_finished  # type: ignore[method-assign]
    if lie == "subtol":  # in the worker, which knows the ratings (the soc cones' s); every iteration
        honest_solve = AreaWorker.solve

        def solve(self, tau, lam, rho=None):
            out = honest_solve(self, tau, lam, rho)
            if not out.solution.ok or self.config is None:
                return out
            qp = self.config.qp
            rating = np.asarray(qp.soc_s, dtype=float) * qp.s_base_kw
            pv = out.pv + 0.019 * np.concatenate([rating, rating]) if len(out.pv) else out.pv
            return replace(out, solution=replace(out.solution, gamma=np.asarray(out.solution.gamma) + 9e-5), pv=pv)

        AreaWorker.solve = solve  # type: ignore[method-assign]
    print(f"insider_agent (TEST-ONLY): lying '{lie}' in iterations {first}..{last}", flush=True)


if __name__ == "__main__":
    install(sys.argv[1])
    sys.exit(agent_cli.main(sys.argv[2:]))
