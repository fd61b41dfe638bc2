"""``extods plot``: the figures and report.md of a run, sweep, campaign or comparison folder."""

from __future__ import annotations

import argparse
from pathlib import Path

from extods.cli.common import result_dir, usage_error


def cmd_plot(args: argparse.Namespace) -> int:
    from extods.plots import PlotError, plot_any

    if args.out is not None and Path(args.dir).is_dir():
        result_dir(args.out)
    try:
        written = plot_any(args.dir, pdf=args.pdf, out_dir=args.out, report=not args.no_report)
    except PlotError as exc:
        raise usage_error(str(exc)) from None
    for p in written:
        print(p)
    if not args.no_report:
        print(Path(args.dir) / "report.md")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("plot", help="draw the figures of a run, sweep, campaign or comparison folder",
                       description="Draw the figures of a result folder (its kind is told by its files) as PNG "
                                   "(and PDF) into DIR/figures, and write or update DIR/report.md.")
    p.add_argument("dir", metavar="DIR", help="a run, sweep, campaign or comparison folder")
    p.add_argument("--pdf", action="store_true", help="write a PDF beside every PNG")
    p.add_argument("--out", metavar="FIGDIR", help="folder for the figures (default: DIR/figures)")
    p.add_argument("--no-report", action="store_true", help="leave DIR/report.md alone")
    p.set_defaults(func=cmd_plot)
