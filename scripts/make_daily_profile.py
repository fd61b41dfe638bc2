"""Write configs/profiles/ieee123_day.csv: one day of 15-min multipliers for the IEEE 123 day case.

The shapes are the project's own, synthetic (no measured data):

- ``loads`` (residential feeder): a night and midday base of about 0.67, a morning bump around 07:30 and an
  evening peak around 19:30, as the sum of a constant and two Gaussian bumps, scaled so that the evening
  peak is 1.0. The multiplier applies to the case's loads (configs/ieee123_5area_day.toml: 1.5 x the
  feeder's nominal load), so the evening peak is the default case's heavy-load hour and the night about the
  feeder's nominal load: with the regulator taps held where they settle at nominal load (as the linear
  model assumes) a deeper night valley would put the whole night above 1.05 pu. Reactive power follows
  the same multiplier.
- ``pvs`` (clear sky): sunrise 05:50, sunset 20:10, solar noon 13:00 (a June day at mid latitude, daylight
  saving time); the multiplier is ``sin(pi (t - sunrise) / (sunset - sunrise)) ** 1.25`` (the ``1.25`` stands
  in for the air mass: a flatter top than a sine), 0 at night, scaled to peak at 1.0. It multiplies each PV
  unit's ``kw_available`` (the day case states it at the unit's kVA rating), so at the clear-sky noon every
  inverter may deliver its rating.

Each value is the multiplier at the start of its 15-min period (``time`` HH:MM; the CSV profile format is in
docs/operation.md). Run ``python scripts/make_daily_profile.py [--out FILE]``; the output is deterministic.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DEFAULT_OUT = REPO / "configs" / "profiles" / "ieee123_day.csv"
POINTS = 96  # 15-min periods of one day
SUNRISE_H, SUNSET_H = 5.0 + 50 / 60, 20.0 + 10 / 60


def residential(hour: float) -> float:
    """The load multiplier before scaling (see the module docstring)."""
    morning = 0.16 * math.exp(-(((hour - 7.5) / 1.4) ** 2))
    evening = 0.33 * math.exp(-(((hour - 19.5) / 2.3) ** 2))
    evening += 0.33 * math.exp(-(((hour + 24 - 19.5) / 2.3) ** 2))  # the previous evening's tail after midnight
    return 0.67 + morning + evening


def clear_sky(hour: float) -> float:
    """The PV multiplier (see the module docstring)."""
    if not SUNRISE_H < hour < SUNSET_H:
        return 0.0
    return math.sin(math.pi * (hour - SUNRISE_H) / (SUNSET_H - SUNRISE_H)) ** 1.25


def rows() -> list[tuple[str, float, float]]:
    hours = [k * 24.0 / POINTS for k in range(POINTS)]
    load = [residential(h) for h in hours]
    peak = max(load)
    return [(f"{int(h):02d}:{round((h % 1) * 60):02d}", ld / peak, clear_sky(h)) for h, ld in zip(hours, load,
                                                                                                  strict=True)]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help="CSV to write (default: %(default)s)")
    args = parser.parse_args(argv)
    lines = [
        "# IEEE 123 day case: synthetic residential load and clear-sky PV multipliers, 15-min periods.",
        "# Made by scripts/make_daily_profile.py (its docstring says how); docs/operation.md has the format.",
        "time,loads,pvs",
    ]
    lines += [f"{t},{ld:.4f},{pv:.4f}" for t, ld, pv in rows()]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("\n".join(lines) + "\n", encoding="utf-8")
    print(f"wrote {args.out} ({POINTS} periods)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
