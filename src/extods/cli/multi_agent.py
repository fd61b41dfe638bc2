"""``extods-agent --areas 1-20``: several areas' agents in one process (one event loop, one socket,
codec and solver thread per area), for a lab with a few boards or one laptop.

Each area's agent is built exactly as ``extods-agent --area N`` builds it (``agent_from_args`` on a
copy of the arguments), with its key from ``--key-dir DIR/area-N.key``; ``--setpoints-out`` must
then contain ``{area}``; ``--seed S`` gives area N the seed ``S * 1000 + N`` (what ``extods run``
gives its agents).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from typing import TYPE_CHECKING

from extods.cli.agent_base import PROG, AgentUsageError, say
from extods.errors import ExtodsError

if TYPE_CHECKING:
    from extods.net.agent import LiveAgent


#: builds one area's agent from its copy of the arguments (``extods.cli.agent.agent_from_args``, passed in: this
#: module is imported by that one)
AgentBuilder = Callable[[argparse.Namespace], "LiveAgent"]


def agents_from_args(args: argparse.Namespace, build_agent: AgentBuilder) -> list[LiveAgent]:
    from extods.net.keys import key_path
    from extods.net.multi_agent import parse_area_list

    try:
        areas = parse_area_list(args.areas)
    except ExtodsError as exc:
        raise AgentUsageError(str(exc)) from None
    if args.key_file is not None and len(areas) > 1:
        raise AgentUsageError(f"--key-file holds one area's key; for --areas {args.areas} give --key-dir DIR "
                              "with area-N.key files (extods keys writes them)")
    if args.key_file is None and args.key_dir is None:
        raise AgentUsageError(f"--areas {args.areas}: give --key-dir DIR with area-N.key files")
    if args.setpoints_out and len(areas) > 1 and "{area}" not in args.setpoints_out:
        raise AgentUsageError(f"--setpoints-out {args.setpoints_out!r}: with several areas the file name must "
                              "contain {area}")
    agents = []
    for area in areas:
        one = argparse.Namespace(**vars(args))
        one.area = area
        one.key_file = args.key_file or str(key_path(args.key_dir, area))
        if args.setpoints_out:
            one.setpoints_out = args.setpoints_out.replace("{area}", str(area))
        one.seed = None if args.seed is None else args.seed * 1000 + area
        agents.append(build_agent(one))
    return agents


def main_multi(args: argparse.Namespace, build_agent: AgentBuilder) -> int:
    """What ``extods-agent`` does for ``--areas``: exit 0 when every agent ended, 2 on bad input."""
    try:
        agents = agents_from_args(args, build_agent)
        from extods.net.agent import peak_rss_kib
        from extods.net.loop import run
        from extods.net.multi_agent import serve_agents

        sys.setswitchinterval(0.0005)  # as the single agent: the loop gets the GIL back quickly
        areas_txt = ",".join(str(a.area) for a in agents)

        def started() -> None:
            say(f"areas {areas_txt} ({len(agents)} agents in one process): contacting the coordinator at "
                 f"{args.coordinator}")

        reasons = run(serve_agents(agents, on_started=started))
    except AgentUsageError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"{PROG}: error: {args.coordinator}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return 130
    for agent in agents:
        drops = ", ".join(f"{k} {v}" for k, v in sorted(agent.codec.drops.items()) if v) or "none"
        say(f"area {agent.area}: exiting ({reasons[agent.area]}); {agent.registrations} registration(s), "
             f"dropped datagrams: {drops}")
    rss = peak_rss_kib()
    if rss:
        say(f"areas {areas_txt}: peak RSS {rss / 1024:.1f} MiB (the whole process)")
    return 0
