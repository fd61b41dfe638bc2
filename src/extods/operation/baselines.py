"""The baselines of a day in OpenDSS: what the inverters do on their own (issue 12 item 5, issue 20 item 3).

``no-control`` (unity power factor, all the available power), ``volt-var`` (IEEE 1547-2018 Volt-VAR,
category B), ``volt-watt`` (1547 Volt-VAR and Volt-Watt together, category B) and ``pf-0.95-absorbing``
(a fixed power factor of 0.95, absorbing); the controls are in ``extods.operation.inverter_controls``.

Every period's loads and PV availability come from a :class:`~extods.operation.profiles.ProfileSource`;
one :class:`~extods.operation.ac_check.ACChecker` solves all of them, one strategy after the other (a
local control starts each period from where the previous period left it, as an inverter does).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

from extods.case.operation import BASELINE_NAMES
from extods.feeder.model import Feeder
from extods.operation.ac_check import ACChecker
from extods.operation.metrics import PeriodMetrics, StrategyMetrics, TapCounter, day_metrics, period_metrics
from extods.operation.profiles import ProfileSource

BASELINES: tuple[str, ...] = BASELINE_NAMES  # "no-control", "volt-var", "volt-watt", "pf-0.95-absorbing"


def run_baselines(
    feeder: Feeder,
    source: ProfileSource,
    periods: int | Iterable[int],
    *,
    strategies: Sequence[str] = BASELINES,
    v_band_pu: tuple[float, float] = (0.95, 1.05),
    checker: ACChecker | None = None,
) -> dict[str, StrategyMetrics]:
    """Run ``periods`` (a count from period 0, or the period numbers) of each baseline in OpenDSS.

    Returns the day's metrics per strategy; each holds its per-period values (``per_period``, the
    ``envelope`` of v_min / v_max per period for the figures). ``checker``: one compiled for ``feeder``
    already (its band is used then). A period whose AC solve fails raises (DssSolveError, one line).
    """
    numbers = list(range(periods)) if isinstance(periods, int) else list(periods)
    checker = checker or ACChecker(feeder, v_band_pu=v_band_pu)
    inputs = [source.inputs(k) for k in numbers]
    out: dict[str, StrategyMetrics] = {}
    taps = TapCounter(checker.initial_tap_ratios_pu)
    for strategy in strategies:
        rows: list[PeriodMetrics] = []
        for inp in inputs:
            ac = checker.solve(inp, setpoints=None, strategy=strategy)  # type: ignore[arg-type]
            rows.append(period_metrics(ac, period=inp.period, period_s=inp.period_s,
                                       tap_operations=taps.operations(strategy, ac.tap_ratios_pu,
                                                                                  ac.tap_steps_pu)))
        out[strategy] = day_metrics(strategy, rows)
    return out
