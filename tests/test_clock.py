"""Clock offset estimation: min-delay filter, RTT split, rejection, tracking a stepped clock."""

from __future__ import annotations

import math

import numpy as np
import pytest

from extods.clock import ClockSample, OffsetEstimator, rtt_s

T0 = 1.7e9  # epoch-like coordinator stamps, so rounding at realistic magnitudes is exercised


def exchange(t1: float, theta: float, dd: float, tlo: float, du: float) -> tuple[float, float, float, float]:
    """The four stamps of one exchange with agent clock = coordinator clock + theta."""
    t2 = t1 + dd + theta
    t3 = t2 + tlo
    t4 = t1 + dd + tlo + du
    return t1, t2, t3, t4


def test_rtt_helper_ignores_offset_and_agent_time() -> None:
    stamps = exchange(T0, theta=-7.0, dd=0.012, tlo=0.3, du=0.034)
    assert rtt_s(*stamps) == pytest.approx(0.046, abs=1e-6)  # epoch stamps carry ~0.24 us ulp
    assert rtt_s(10.0, 13.0, 13.5, 11.0) == 0.5  # exact in binary


def test_empty_estimator_has_no_estimate() -> None:
    est = OffsetEstimator()
    assert est.offset_s is None
    assert est.delay_s is None
    assert est.split(*exchange(T0, 1.0, 0.01, 0.1, 0.01)) == (None, None)


def test_symmetric_sample_gives_exact_offset_and_split() -> None:
    est = OffsetEstimator()
    stamps = exchange(T0, theta=2.5, dd=0.020, tlo=0.150, du=0.020)
    sample = est.add(*stamps)
    assert isinstance(sample, ClockSample)
    assert sample.offset_s == pytest.approx(2.5, abs=1e-6)
    assert sample.delay_s == pytest.approx(0.040, abs=1e-6)
    assert sample.t4 == stamps[3]
    dd, du = est.split(*stamps)
    assert dd is not None and du is not None
    assert dd == pytest.approx(0.020, abs=1e-6)
    assert du == pytest.approx(0.020, abs=1e-6)
    assert dd + du == pytest.approx(rtt_s(*stamps), abs=1e-12)


def test_split_of_asymmetric_sample_uses_current_estimate() -> None:
    est = OffsetEstimator()
    est.add(*exchange(T0, theta=2.5, dd=0.001, tlo=0.1, du=0.001))  # exact offset from a symmetric sample
    stamps = exchange(T0 + 1.0, theta=2.5, dd=0.050, tlo=0.1, du=0.010)
    dd, du = est.split(*stamps)
    assert dd == pytest.approx(0.050, abs=1e-6)
    assert du == pytest.approx(0.010, abs=1e-6)
    assert dd + du == pytest.approx(rtt_s(*stamps), abs=1e-12)


def test_asymmetric_random_delays_recover_offset_within_1ms() -> None:
    rng = np.random.default_rng(20240607)
    theta = 2.5
    est = OffsetEstimator(window=16)
    naive = []
    errors = []
    for i in range(300):
        if i % 10 == 3:  # a few quiet moments on the radio link
            dd, du = rng.uniform(0.0010, 0.0015), rng.uniform(0.0010, 0.0015)
        else:
            dd, du = rng.uniform(0.010, 0.030), rng.uniform(0.020, 0.060)
        stamps = exchange(T0 + 0.2 * i, theta, dd, rng.uniform(0.005, 0.12), du)
        sample = est.add(*stamps)
        assert sample is not None
        naive.append(sample.offset_s)
        if i >= 3:  # a quiet sample has been seen and every later window of 16 holds one
            assert est.offset_s is not None
            errors.append(abs(est.offset_s - theta))
    assert max(errors) < 1e-3
    # the filter matters: averaging every sample is biased by (E[dD] - E[dU]) / 2, about -9 ms here
    assert abs(float(np.mean(naive)) - theta) > 5e-3
    assert est.rejected == 0
    assert est.accepted == 300


def test_filter_prefers_min_delay_sample_not_latest() -> None:
    est = OffsetEstimator(window=8)
    est.add(*exchange(T0, theta=1.0, dd=0.030, tlo=0.1, du=0.010))  # offset sample 1.010, delay 40 ms
    est.add(*exchange(T0 + 1, theta=1.0, dd=0.002, tlo=0.1, du=0.004))  # offset sample 0.999, delay 6 ms
    est.add(*exchange(T0 + 2, theta=1.0, dd=0.010, tlo=0.1, du=0.050))  # offset sample 0.980, delay 60 ms
    assert est.offset_s == pytest.approx(0.999, abs=1e-6)
    assert est.delay_s == pytest.approx(0.006, abs=1e-6)


def test_equal_delays_latest_wins() -> None:
    est = OffsetEstimator(window=8)
    est.add(0.0, 1.0, 1.5, 1.0)  # delay 0.5, offset 0.25 (all exact in binary)
    est.add(10.0, 13.0, 13.5, 11.0)  # delay 0.5, offset 2.75
    assert est.delay_s == 0.5
    assert est.offset_s == 2.75


@pytest.mark.parametrize(
    "stamps",
    [
        (10.0, 12.0, 11.9, 10.5),  # agent replied before it received
        (10.0, 12.0, 12.4, 10.3),  # negative delay: 0.3 s round trip around 0.4 s of agent time
        (10.0, math.nan, 12.1, 10.3),
        (10.0, 12.0, math.inf, 10.3),
    ],
)
def test_bad_samples_are_rejected_and_counted(stamps: tuple[float, float, float, float]) -> None:
    est = OffsetEstimator()
    good = exchange(0.0, theta=2.0, dd=0.01, tlo=0.1, du=0.01)
    est.add(*good)
    assert est.add(*stamps) is None
    assert est.rejected == 1
    assert est.accepted == 1
    assert len(est.samples) == 1
    assert est.offset_s == pytest.approx(2.0, abs=1e-9)


def test_zero_delay_is_accepted() -> None:
    est = OffsetEstimator()
    assert est.add(5.0, 7.0, 7.5, 5.5) is not None
    assert est.delay_s == 0.0
    assert est.offset_s == pytest.approx(2.0)


def test_offset_step_is_tracked_after_window_samples() -> None:
    window = 4
    est = OffsetEstimator(window=window)
    t = T0
    for _ in range(window):  # old clock: offset 1.0 with very low delay
        est.add(*exchange(t, theta=1.0, dd=0.001, tlo=0.05, du=0.001))
        t += 0.2
    assert est.offset_s == pytest.approx(1.0, abs=1e-6)
    for i in range(window):  # agent clock stepped by +2 s; the new samples are slower
        est.add(*exchange(t, theta=3.0, dd=0.020, tlo=0.05, du=0.020))
        t += 0.2
        if i < window - 1:  # an old low-delay sample is still in the window
            assert est.offset_s == pytest.approx(1.0, abs=1e-6)
    assert est.offset_s == pytest.approx(3.0, abs=1e-6)
    assert est.delay_s == pytest.approx(0.040, abs=1e-6)
    assert len(est.samples) == window


@pytest.mark.parametrize("window", [0, -1, 2.5, True])
def test_bad_window_is_refused(window: object) -> None:
    with pytest.raises(ValueError, match="window"):
        OffsetEstimator(window=window)  # type: ignore[arg-type]
