"""The public entry points: one ``plot_<kind>`` per folder kind and ``plot_any`` that picks the kind."""

from __future__ import annotations

from pathlib import Path

from extods.plots.campaign import campaign_tables, draw_campaign, load_campaign
from extods.plots.common import PlotError, Written
from extods.plots.comparison import comparison_tables, draw_comparison, load_comparison
from extods.plots.operation import plot_operation as draw_operation
from extods.plots.report import write_report
from extods.plots.run import draw_run, load_run, run_tables
from extods.plots.sweep import draw_sweep, load_sweep, sweep_tables

# kind -> the files that identify it (any one of the alternatives; checked in this order)
FOLDER_KINDS: dict[str, tuple[str, ...]] = {
    "operation": ("operation_summary.json", "periods.csv"),
    "comparison": ("compare_summary.json",),
    "sweep": ("sweep_summary.json", "sweep.csv"),
    "campaign": ("campaign.csv", "fit.json"),
    "run": ("summary.json", "iterations.csv"),
}


def detect_kind(folder: str | Path) -> str | None:
    """``operation``, ``run``, ``sweep``, ``campaign`` or ``comparison`` by the files present; None when none fits.

    The files each kind is made of: a comparison has compare_summary.json; a sweep sweep.csv and
    sweep_summary.json (either is enough: a sweep cut short may lack its summary); a campaign
    campaign.csv and/or fit.json; a run summary.json and/or iterations.csv (a crashed run has no
    summary).
    """
    d = Path(folder)
    for kind, names in FOLDER_KINDS.items():
        if any((d / n).is_file() for n in names):
            return kind
    return None


def _finish(folder: Path, out_dir: Path | None, kind: str, tables: str, written: list[Written],
            report: bool) -> list[Path]:
    if report:
        write_report(folder, f"{kind.capitalize()} {folder.resolve().name}", tables, written)
    return [p for w in written for p in w.paths]


def _out(folder: Path, out_dir: str | Path | None) -> Path:
    return Path(out_dir) if out_dir is not None else folder / "figures"


def plot_run(run_dir: str | Path, *, pdf: bool = False, out_dir: str | Path | None = None,
             report: bool = True) -> list[Path]:
    """Figures of one run folder (into ``run_dir/figures`` unless ``out_dir``); the files written.

    Draws what is readable even from a crashed run (no summary.json, a CSV cut mid-row); PlotError
    when nothing is. With ``report``, writes or updates ``run_dir/report.md``.
    """
    folder = Path(run_dir)
    run = load_run(folder)
    written = draw_run(run, _out(folder, out_dir), pdf=pdf)
    if not written:
        raise PlotError(f"{folder}: nothing to plot (no iteration rows and no per-area results)")
    return _finish(folder, out_dir, "run", run_tables(run), written, report)


def plot_sweep(sweep_dir: str | Path, *, pdf: bool = False, out_dir: str | Path | None = None,
               report: bool = True) -> list[Path]:
    """Figures of a threshold sweep (sweep.csv, sweep_summary.json, runs/)."""
    folder = Path(sweep_dir)
    sweep = load_sweep(folder)
    written = draw_sweep(sweep, _out(folder, out_dir), pdf=pdf)
    if not written:
        raise PlotError(f"{folder}: nothing to plot (no sweep rows with results)")
    return _finish(folder, out_dir, "sweep", sweep_tables(sweep), written, report)


def plot_comparison(compare_dir: str | Path, *, pdf: bool = False, out_dir: str | Path | None = None,
                    report: bool = True) -> list[Path]:
    """Figures of a policy comparison (compare_summary.json, runs/<policy>/rep-N/)."""
    folder = Path(compare_dir)
    comp = load_comparison(folder)
    written = draw_comparison(comp, _out(folder, out_dir), pdf=pdf)
    if not written:
        raise PlotError(f"{folder}: nothing to plot (compare_summary.json lists no policy with results)")
    return _finish(folder, out_dir, "comparison", comparison_tables(comp), written, report)


def plot_campaign(campaign_dir: str | Path, *, pdf: bool = False, out_dir: str | Path | None = None,
                  report: bool = True) -> list[Path]:
    """Figures of an RTT/Tlo campaign (campaign.csv, fit.json)."""
    folder = Path(campaign_dir)
    camp = load_campaign(folder)
    written = draw_campaign(camp, _out(folder, out_dir), pdf=pdf)
    if not written:
        raise PlotError(f"{folder}: nothing to plot (no campaign row with a Thr*, no fit points)")
    return _finish(folder, out_dir, "campaign", campaign_tables(camp), written, report)


def plot_operation(folder: str | Path, *, pdf: bool = False, out_dir: str | Path | None = None,
                   report: bool = True) -> list[Path]:
    """Figures and report.md of a day of continuous operation (periods.csv, operation_summary.json)."""
    return draw_operation(folder, pdf=pdf, out_dir=out_dir, report=report)


PLOTTERS = {"operation": plot_operation, "run": plot_run, "sweep": plot_sweep, "comparison": plot_comparison,
            "campaign": plot_campaign}


def plot_any(folder: str | Path, pdf: bool = False, *, out_dir: str | Path | None = None,
             report: bool = True) -> list[Path]:
    """Detect the folder's kind and draw its figures; PlotError (one line) when nothing fits."""
    d = Path(folder)
    if not d.is_dir():
        raise PlotError(f"{d}: not a folder")
    kind = detect_kind(d)
    if kind is None:
        raise PlotError(f"{d}: nothing to plot (expected a run, sweep, campaign or comparison folder: "
                        "summary.json/iterations.csv, sweep.csv, campaign.csv/fit.json or compare_summary.json)")
    return PLOTTERS[kind](d, pdf=pdf, out_dir=out_dir, report=report)
