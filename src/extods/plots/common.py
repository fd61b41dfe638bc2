"""What every figure shares: tolerant file readers, a greyscale-safe style, saving, schedule windows.

Figures are drawn on bare ``matplotlib.figure.Figure`` objects (the Agg canvas, no pyplot): no
display is needed, no global figure state is kept, and a caller's own pyplot session is untouched.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
from collections.abc import Iterable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import matplotlib
import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.patches import Patch

from extods.errors import ExtodsError


class PlotError(ExtodsError, ValueError):
    """Nothing plottable, or an input file that cannot be read: one line naming the file."""


@dataclass(frozen=True)
class Written:
    """One figure on disk: its PNG, its PDF (with ``pdf=True``) and the caption the report shows."""

    png: Path
    pdf: Path | None
    caption: str

    @property
    def paths(self) -> list[Path]:
        return [self.png] + ([self.pdf] if self.pdf is not None else [])


# -- reading ---------------------------------------------------------------------------------------
def load_json(path: Path) -> dict[str, Any]:
    """A JSON object from ``path``; PlotError (one line) when it is unreadable or not an object."""
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as exc:
        raise PlotError(f"{path}: cannot read ({exc.strerror})") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise PlotError(f"{path}: not valid JSON ({exc.msg} at line {exc.lineno})") from None
    if not isinstance(data, dict):
        raise PlotError(f"{path}: expected a JSON object, found {type(data).__name__}")
    return data


def read_rows(path: Path) -> list[dict[str, str]]:
    """CSV rows as dicts, keeping only what a crash cannot have damaged.

    The result files are written row by row, so a run that died leaves at most one partial last row:
    a last line without its newline is dropped, and so is any row whose field count differs from the
    header's. A missing or empty file gives no rows.
    """
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except FileNotFoundError:
        return []
    except OSError as exc:
        raise PlotError(f"{path}: cannot read ({exc.strerror})") from None
    if text and not text.endswith("\n"):
        text = text[: text.rfind("\n") + 1]
    reader = csv.reader(io.StringIO(text))
    header = next(reader, None)
    if not header:
        return []
    header = [h.strip() for h in header]
    return [dict(zip(header, row, strict=True)) for row in reader if len(row) == len(header)]


def num(value: Any) -> float:
    """A float from a CSV cell or JSON value; NaN for empty, null, or anything unparsable."""
    if value is None or isinstance(value, bool):
        return float(value) if isinstance(value, bool) else math.nan
    if isinstance(value, int | float):
        return float(value)
    try:
        return float(str(value).strip())
    except ValueError:
        return math.nan


def truthy(value: Any) -> bool:
    """A CSV or JSON flag: True, 1, "1", "true", "True", "yes"."""
    if isinstance(value, str):
        return value.strip().lower() in ("1", "true", "yes", "y")
    return bool(value)


def column(rows: Sequence[Mapping[str, str]], key: str) -> np.ndarray:
    """One column of ``rows`` as floats (NaN where missing)."""
    return np.array([num(r.get(key)) for r in rows], dtype=float)


def mean_std(values: Iterable[float]) -> tuple[float, float, int]:
    """Mean, sample standard deviation (0 for one value) and count of the finite values."""
    arr = np.array([v for v in values if math.isfinite(v)], dtype=float)
    if arr.size == 0:
        return math.nan, math.nan, 0
    return float(arr.mean()), float(arr.std(ddof=1)) if arr.size > 1 else 0.0, int(arr.size)


def finite(x: Any) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)


# -- style -----------------------------------------------------------------------------------------
# Series are told apart by marker and line style first, colour second (Okabe-Ito colours, which also
# differ in lightness), so a greyscale print stays readable.
COLORS = ("#000000", "#0072B2", "#D55E00", "#009E73", "#CC79A7", "#E69F00", "#56B4E9", "#7F7F7F")
MARKERS = ("o", "s", "^", "D", "v", "P", "X", "*")
LINESTYLES: tuple[Any, ...] = ("-", "--", "-.", ":", (0, (5, 1, 1, 1, 1, 1)), (0, (1, 1)), (0, (8, 2)), (0, (3, 3)))
HATCHES = ("//", "\\\\", "xx", "..", "oo", "++", "--", "**")
# bar faces: light to mid greys with a colour tint, so hatching stays visible on every one of them
BAR_FACES = ("#bdd7ee", "#f4c7a1", "#c5e0b4", "#e6c9e0", "#ffe699", "#d9d9d9", "#a9d1f0", "#f8cbad")

RC: dict[str, Any] = {
    "figure.dpi": 100,
    "savefig.dpi": 150,
    "font.size": 10,
    "axes.titlesize": 11,
    "axes.labelsize": 10,
    "legend.fontsize": 8.5,
    "legend.framealpha": 0.9,
    "axes.grid": True,
    "axes.axisbelow": True,
    "grid.alpha": 0.35,
    "grid.linestyle": ":",
    "lines.linewidth": 1.4,
    "lines.markersize": 5,
    "hatch.linewidth": 0.7,
    "errorbar.capsize": 3,
    "pdf.fonttype": 42,
}


def series(i: int) -> dict[str, Any]:
    """Line keywords for the i-th series: colour, marker and line style."""
    return {"color": COLORS[i % len(COLORS)], "marker": MARKERS[i % len(MARKERS)],
            "linestyle": LINESTYLES[i % len(LINESTYLES)]}


def bar_style(i: int) -> dict[str, Any]:
    """Bar keywords for the i-th group: tinted face, black edge, a hatch."""
    return {"facecolor": BAR_FACES[i % len(BAR_FACES)], "edgecolor": "black", "hatch": HATCHES[i % len(HATCHES)],
            "linewidth": 0.8}


def markevery(n: int, marks: int = 15) -> int:
    """Every how many points to put a marker so that about ``marks`` show."""
    return max(1, n // marks)


@contextmanager
def styled() -> Iterator[None]:
    with matplotlib.rc_context(RC):
        yield


def new_figure(width_in: float = 7.5, height_in: float = 4.5, nrows: int = 1, ncols: int = 1,
               **kwargs: Any) -> tuple[Figure, Any]:
    """A Figure on the Agg canvas and its axes (a single Axes, or an array for several)."""
    fig = Figure(figsize=(width_in, height_in), layout="constrained")
    axes = fig.subplots(nrows, ncols, squeeze=True, **kwargs)
    return fig, axes


def save(fig: Figure, out_dir: Path, stem: str, caption: str, *, pdf: bool) -> Written:
    """Write ``stem.png`` (and ``stem.pdf``) into ``out_dir``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    png = out_dir / f"{stem}.png"
    fig.savefig(png, format="png", metadata={"Software": None})
    pdf_path = None
    if pdf:
        pdf_path = out_dir / f"{stem}.pdf"
        fig.savefig(pdf_path, format="pdf", metadata={"CreationDate": None})
    return Written(png, pdf_path, caption)


def note(ax: Axes, text: str, *, loc: str = "upper right") -> None:
    """A small boxed remark inside the axes (e.g. what is missing from the data)."""
    x, ha = (0.98, "right") if "right" in loc else (0.02, "left")
    y, va = (0.97, "top") if "upper" in loc else (0.03, "bottom")
    ax.text(x, y, text, transform=ax.transAxes, ha=ha, va=va, fontsize=8.5,
            bbox={"boxstyle": "round", "facecolor": "white", "edgecolor": "0.6", "alpha": 0.9})


def fmt_s(value: Any, digits: int = 3) -> str:
    return f"{value:.{digits}f}" if finite(value) else "-"


def threshold_label(thr_s: float) -> str:
    return f"{thr_s:g} s"


# -- impairment schedules --------------------------------------------------------------------------
@dataclass(frozen=True)
class ScheduleWindows:
    """The degraded intervals of one impairment schedule, on the run's time axis."""

    label: str
    intervals: tuple[tuple[float, float], ...]


def schedule_windows(impairment: Any, t_end_s: float, *, offset_s: float = 0.0) -> list[ScheduleWindows]:
    """Intervals ``[start + k period, start + k period + duration)`` inside ``[0, t_end_s]``.

    ``impairment`` is summary.json's ``impairment`` (``Impairment.describe()``): ``schedules`` is a
    list of ``{name, start_s, period_s (null: one window), duration_s, areas, links, ...}``. The
    schedule clock's zero sits ``offset_s`` before the run's time zero (the first iteration).
    """
    if not isinstance(impairment, Mapping):
        return []
    out: list[ScheduleWindows] = []
    for i, sched in enumerate(impairment.get("schedules") or []):
        if not isinstance(sched, Mapping):
            continue
        start, period = num(sched.get("start_s", 0.0)), num(sched.get("period_s"))
        duration = num(sched.get("duration_s"))
        if not (math.isfinite(start) and math.isfinite(duration) and duration > 0):
            continue
        start -= offset_s
        spans: list[tuple[float, float]] = []
        if math.isfinite(period) and period > 0:
            k = math.floor((0.0 - start) / period) if start < 0 else 0
            t = start + k * period
            while t < t_end_s and len(spans) < 10_000:
                lo, hi = max(t, 0.0), min(t + duration, t_end_s)
                if hi > lo:
                    spans.append((lo, hi))
                t += period
        else:
            lo, hi = max(start, 0.0), min(start + duration, t_end_s)
            if hi > lo:
                spans.append((lo, hi))
        name = str(sched.get("name") or f"schedule {i + 1}")
        where = []
        if sched.get("areas"):
            where.append("areas " + ",".join(str(a) for a in sched["areas"]))
        if sched.get("links"):
            where.append("/".join(str(x) for x in sched["links"]))
        label = f"{name} (degraded" + (", " + "; ".join(where) if where else "") + ")"
        if spans:
            out.append(ScheduleWindows(label, tuple(spans)))
    return out


def shade_windows(ax: Axes, windows: Sequence[ScheduleWindows]) -> list[Patch]:
    """Shade the windows (grey with a hatch per schedule); returns legend handles."""
    handles: list[Patch] = []
    for i, w in enumerate(windows):
        hatch = ("///", "\\\\\\", "...", "xxx")[i % 4]
        for lo, hi in w.intervals:
            ax.axvspan(lo, hi, facecolor="0.85", edgecolor="0.55", hatch=hatch, linewidth=0, alpha=0.6, zorder=0)
        handles.append(Patch(facecolor="0.85", edgecolor="0.55", hatch=hatch, label=w.label))
    return handles


def relpath(target: Path, start: Path) -> str:
    """``target`` relative to ``start`` with forward slashes (for markdown links)."""
    return Path(os.path.relpath(target, start)).as_posix()
