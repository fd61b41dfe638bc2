"""``extods trace``: a live run's recorded network as an impairment file the simulator replays."""

from __future__ import annotations

import argparse
from pathlib import Path

from extods.cli.common import usage_error


def cmd_trace(args: argparse.Namespace) -> int:
    from extods.impairment import load_impairment
    from extods.impairment.trace import TraceError, trace_from_run, write_trace_toml

    try:
        data = trace_from_run(args.run_dir, end=args.end)
    except TraceError as exc:
        raise usage_error(str(exc)) from None
    out = Path(args.output)
    if out.parent and not out.parent.is_dir():
        raise usage_error(f"-o {out}: folder {out.parent} does not exist")
    write_trace_toml(out, data)
    load_impairment(out)  # what was written reads back (a bug otherwise, never the user's input)
    areas = data["areas"]
    samples = sum(len(a["lost"]) for a in areas.values())
    lost = sum(sum(a["lost"]) for a in areas.values())
    print(f"{len(areas)} areas, {samples} samples ({lost} lost), clock source {data['clock_source'] or 'unknown'}, "
          f"end {args.end} -> {out}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("trace", help="turn a live run's recorded delays into an impairment file (kind = \"trace\")",
                       description="Read RUN_DIR/area_iterations.csv (per area, in iteration order: dD, dU, Tlo, "
                                   "lost) and write an impairment file of kind \"trace\" that extods sim, sweep and "
                                   "operate replay sample by sample (docs/impairments.md, Traces).")
    p.add_argument("run_dir", metavar="RUN_DIR", help="the folder of a run (extods run, extods-coordinator)")
    p.add_argument("-o", "--output", metavar="FILE", required=True, help="the trace file to write (TOML)")
    p.add_argument("--end", choices=("cycle", "stop"), default="cycle",
                   help="past the last sample: start again (cycle, the default) or lose every iteration (stop)")
    p.set_defaults(func=cmd_trace)
