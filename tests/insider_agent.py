"""TEST-ONLY: an ``extods-agent`` whose solve output lies: an insider that holds a valid key.

Never installed and not part of any command: tests/test_adversary.py runs it as a real process in
place of ``python -m extods.cli.agent``. It patches ``AgentMachine.solve_finished`` (what the agent
reports after each solve), then runs the real agent CLI with the rest of its arguments.

    python tests/insider_agent.py LIE[:K1-K2] <extods-agent arguments>

LIE is ``bias`` (gamma + 0.01), ``objective`` (objective + 1), ``setpoints`` (every PV setpoint 1e9 kW)
or ``huge`` (gamma 1e300); with ``:K1-K2`` it lies only in iterations K1..K2 and is honest otherwise.
"""

from __future__ import annotations

import sys

import numpy as np

from extods.cli import agent as agent_cli
from extods.protocol.agent import AgentMachine

LIES = ("bias", "objective", "setpoints", "huge")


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
        return honest(self, now, gamma=gamma, objective=objective, status=status, t_lo_s=t_lo_s, pv=pv)

    AgentMachine.solve_finished = solve_finished  # type: ignore[method-assign]
    print(f"insider_agent (TEST-ONLY): lying '{lie}' in iterations {first}..{last}", flush=True)


if __name__ == "__main__":
    install(sys.argv[1])
    sys.exit(agent_cli.main(sys.argv[2:]))
