"""Figures of runs, sweeps, comparisons and campaigns, and the report.md that links them.

``plot_any(dir)`` tells the folder's kind by its files and draws every figure the data allow into
``dir/figures/`` (PNG, and PDF with ``pdf=True``), then writes or updates ``dir/report.md``.
docs/figures.md lists the figures and the files each one reads.
"""

from extods.plots.api import (
    FOLDER_KINDS,
    detect_kind,
    plot_any,
    plot_campaign,
    plot_comparison,
    plot_run,
    plot_sweep,
)
from extods.plots.common import PlotError

__all__ = [
    "FOLDER_KINDS",
    "PlotError",
    "detect_kind",
    "plot_any",
    "plot_campaign",
    "plot_comparison",
    "plot_run",
    "plot_sweep",
]
