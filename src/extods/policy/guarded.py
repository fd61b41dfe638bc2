"""``dynamic-guarded``: the paper's dynamic threshold with a floor and a lock-out recovery rule.

The paper's rule Thr = alpha RTT_p + beta Tlo_p (beta = 0.92 < 1) settles just below the slowest area's
own D when RTT is small against Tlo: that area then misses every window, its late samples keep it the
slowest, and ADMM runs on its stale gamma until max_iter. This variant computes the paper's value from
the same batch and then applies, per batch:

- floor: never below ``(1 + margin) * P(D)`` of the slowest area (its own percentile of D = RTT + Tlo
  in the batch, late samples included) plus ``margin_s``;
- recovery: if an area's updates were on time in fewer than ``lu_min`` of the batch's iterations (a
  collapsing LU, lost updates included), the threshold becomes at least ``(1 + margin)`` times that
  area's largest D in the batch, or ``backoff`` times the current threshold when the area sent no
  measurement at all (every update lost), within ``max_s``.

``dynamic`` itself stays exactly the paper's rule.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from extods.policy.base import DelaySample, PolicyError, register_policy
from extods.policy.builtin import DynamicThreshold, finite_param


@register_policy
class GuardedDynamicThreshold(DynamicThreshold):
    """The paper's dynamic rule, floored at the slowest area's own percentile D plus a margin."""

    name = "dynamic-guarded"

    def __init__(
        self,
        thr0_s: float = 0.20,
        batch: int = 5,
        percentile: float = 90.0,
        alpha: float = 1.27,
        beta: float = 0.92,
        min_s: float = 0.0,
        max_s: float = 30.0,
        fit_file: str | None = None,
        margin: float = 0.1,
        margin_s: float = 0.002,
        lu_min: float = 0.6,
        backoff: float = 1.5,
    ) -> None:
        super().__init__(thr0_s=thr0_s, batch=batch, percentile=percentile, alpha=alpha, beta=beta,
                         min_s=min_s, max_s=max_s, fit_file=fit_file)
        n = self.name
        self.margin = finite_param(n, "margin", margin)
        self.margin_s = finite_param(n, "margin_s", margin_s)
        self.lu_min = finite_param(n, "lu_min", lu_min)
        self.backoff = finite_param(n, "backoff", backoff)
        if self.margin < 0 or self.margin_s < 0 or not 0 <= self.lu_min <= 1 or self.backoff < 1:
            raise PolicyError(f"policy {n!r}: need margin >= 0, margin_s >= 0, 0 <= lu_min <= 1, backoff >= 1")
        self.guard_events: list[tuple[int, str, int, float]] = []  # (batch, floor | recovery, area, threshold_s)
        self._lost: dict[int, dict[int, int]] = {}  # batch -> area -> lost updates
        self._areas: set[int] = set()

    def observe(self, sample: DelaySample) -> None:
        self._areas.add(sample.area)
        super().observe(sample)

    def observe_lost(self, area: int, k: int) -> None:
        super().observe_lost(area, k)
        self._areas.add(area)
        b = self._batch_of(k)
        if b > self._closed:
            per = self._lost.setdefault(b, {})
            per[area] = per.get(area, 0) + 1

    def _close(self, b: int, applies_from: int) -> None:
        samples = list(self._open.get(b, {}).values())
        lost = self._lost.pop(b, {})
        super()._close(b, applies_from)  # the paper's value (or the previous one for an empty batch)
        thr = self._thr_s
        by_area: dict[int, list[DelaySample]] = {}
        for s in samples:
            by_area.setdefault(s.area, []).append(s)
        if by_area:
            a_max = max(sorted(by_area), key=lambda a: float(np.mean([s.d_s for s in by_area[a]])))
            d_p = float(np.percentile([s.d_s for s in by_area[a_max]], self.percentile))
            floor = (1.0 + self.margin) * d_p + self.margin_s
            if floor > thr:
                thr = floor
                self.guard_events.append((b, "floor", a_max, floor))
        for area in sorted(self._areas):
            got = by_area.get(area, [])
            on_time = sum(1 for s in got if s.on_time)
            if on_time >= self.lu_min * self.batch:
                continue
            if got:
                need = (1.0 + self.margin) * max(s.d_s for s in got) + self.margin_s
            elif lost.get(area):
                need = self.backoff * thr
            else:
                continue
            if need > thr:
                thr = need
                self.guard_events.append((b, "recovery", area, need))
        self._thr_s = float(min(max(thr, self.min_s), self.max_s))

    def describe(self) -> dict[str, Any]:
        out = super().describe()
        out.update(name=self.name, margin=self.margin, margin_s=self.margin_s, lu_min=self.lu_min,
                   backoff=self.backoff, guard_events=len(self.guard_events))
        return out
