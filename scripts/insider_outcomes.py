"""What an insider (an agent with a valid key that lies) does to a run, measured in the simulator.

For each lie of issue 8 (``bias``: gamma + 0.01, ``objective``: + 1, ``setpoints``: 1e9 kW, ``huge``:
gamma 1e300), one area lies in every iteration (or in ``--iterations K1-K2`` only); the table gives the
run's status, whether it claims "converged", its objective's error against the clean run, the largest
PV setpoint it would write, and its message. The lie is injected by patching the agent state machine
in this process (measurement only: nothing in the package can make an agent lie).

    python scripts/insider_outcomes.py --config configs/ieee123_5area.toml --area 2
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from extods.case.config import load_config
from extods.case.prepared import prepare_case
from extods.policy import policy_from_spec
from extods.protocol.agent import AgentMachine
from extods.sim.runner import Simulation

LIES = ("bias", "objective", "setpoints", "huge")


def lying(area: int, lie: str, first: int, last: int):
    honest = AgentMachine.solve_finished

    def solve_finished(self, now, *, gamma, objective, status, t_lo_s, pv=None):
        k = self._solving.iteration if self._solving is not None else -1
        if self.area == area and first <= k <= last:
            if lie == "bias":
                gamma = np.asarray(gamma, dtype=float) + 0.01
            elif lie == "objective":
                objective = float(objective) + 1.0
            elif lie == "setpoints" and pv is not None:
                pv = np.full(len(pv), 1e9)
            elif lie == "huge":
                gamma = np.full(len(gamma), 1e300)
        return honest(self, now, gamma=gamma, objective=objective, status=status, t_lo_s=t_lo_s, pv=pv)

    return honest, solve_finished


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default="configs/ieee123_5area.toml")
    p.add_argument("--areas", type=int, help="partition into this many areas (default: the config's)")
    p.add_argument("--area", type=int, default=2, help="the lying area")
    p.add_argument("--policy", default="wait-all")
    p.add_argument("--iterations", help="K1-K2: lie only in these iterations")
    args = p.parse_args(argv)
    cfg = load_config(args.config)
    if args.areas:
        cfg.partition.areas = args.areas
    case = prepare_case(cfg)
    first, last = (int(x) for x in args.iterations.split("-")) if args.iterations else (0, 1 << 62)
    clean = Simulation(case, policy_from_spec(args.policy)).run()
    print(f"clean: {clean['status']}, {clean['iterations']} iterations, objective {clean['objective']!r}")
    print("lie        status        converged  iterations  objective error  max |p| kW  message")
    for lie in LIES:
        honest, patched = lying(args.area, lie, first, last)
        AgentMachine.solve_finished = patched  # type: ignore[method-assign]
        try:
            sim = Simulation(case, policy_from_spec(args.policy))
            s = sim.run()
        finally:
            AgentMachine.solve_finished = honest  # type: ignore[method-assign]
        obj = s["objective"]
        ok = obj is not None and np.isfinite(obj)
        err = f"{(obj - clean['objective']) / clean['objective']:+.3%}" if ok else "n/a"
        p_max = max((abs(r[3]) for r in sim.setpoint_rows()), default=0.0)
        print(f"{lie:10s} {s['status']:13s} {s['converged']!s:10s} {s['iterations']:10d}  {err:>15s}  "
              f"{p_max:10.4g}  {s.get('message', '')[:120]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
