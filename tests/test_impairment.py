"""Impairment model: distributions and their means, clipping, traces, loss, duplication, reordering,
schedules, per-area overrides, determinism, scaling, error messages and the shipped calibrations."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from extods.impairment import (
    BurstyLoss,
    Constant,
    Distribution,
    Empirical,
    Impairment,
    ImpairmentError,
    LogNormal,
    Normal,
    Uniform,
    load_impairment,
)

CONFIGS = Path(__file__).resolve().parents[1] / "configs" / "impairments"
N = 100_000


def rng(seed: int = 1) -> np.random.Generator:
    return np.random.default_rng(seed)


def assert_mean_matches(dist: Distribution, n: int = N, seed: int = 1) -> np.ndarray:
    """Sample mean within 5 standard errors (plus a hair) of ``dist.mean_s``."""
    x = dist.samples(rng(seed), n)
    se = float(x.std()) / math.sqrt(n)
    assert abs(float(x.mean()) - dist.mean_s) <= 5 * se + 1e-12, (dist, float(x.mean()), dist.mean_s)
    return x


def write(tmp_path: Path, text: str, name: str = "imp.toml") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def ideal_with(**defaults: object) -> Impairment:
    return Impairment.from_dict({"defaults": defaults})


# --- distributions ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("dist", "expected_mean_s"),
    [
        (Constant(0.042), 0.042),
        (Uniform(0.01, 0.05), 0.03),
        (Normal(0.05, 0.005), 0.05),
        (LogNormal(0.03, 0.3), 0.03 * math.exp(0.045)),
        (LogNormal(0.02, 0.8), 0.02 * math.exp(0.32)),
        (LogNormal.from_mean(0.05, 0.5), 0.05),
        (Empirical([0.01, 0.02, 0.09]), 0.04),
    ],
)
def test_sample_mean_matches_mean_s(dist: Distribution, expected_mean_s: float) -> None:
    assert dist.mean_s == pytest.approx(expected_mean_s, rel=1e-9)
    assert_mean_matches(dist)


def test_lognormal_mean_is_not_its_median() -> None:
    # a wrong formula (mean = median) would be 4.6 % off at sigma 0.3: far more than 5 standard errors
    dist = LogNormal(0.03, 0.3)
    x = dist.samples(rng(), N)
    assert abs(float(x.mean()) - 0.03) > 10 * float(x.std()) / math.sqrt(N)
    assert float(np.median(x)) == pytest.approx(0.03, rel=0.01)


@pytest.mark.parametrize(
    "dist",
    [
        Normal(0.01, 0.02),  # truncated at the default min_s = 0: about 31 % of draws sit at 0
        Normal(0.05, 0.02, min_s=0.04, max_s=0.06),
        Uniform(0.0, 0.1, min_s=0.02, max_s=0.05),
        LogNormal(0.03, 0.8, min_s=0.01, max_s=0.05),
        Empirical([0.0, 0.01, 0.05, 0.2], max_s=0.1),
        Constant(0.3, max_s=0.2),
    ],
)
def test_clipping_bounds_samples_and_mean(dist: Distribution) -> None:
    x = assert_mean_matches(dist)
    assert x.min() >= dist.min_s
    if dist.max_s is not None:
        assert x.max() <= dist.max_s


def test_normal_truncated_at_zero_by_default() -> None:
    dist = Normal(0.01, 0.02)
    x = dist.samples(rng(), N)
    assert x.min() == 0.0
    assert float((x == 0.0).mean()) == pytest.approx(0.3085, abs=0.01)  # Phi(-0.5)
    assert dist.mean_s > 0.01  # the clipped mean is above the untruncated one
    assert dist.mean_s == pytest.approx(0.01 * (1 - 0.3085375) + 0.02 * 0.3520653, rel=1e-5)


def test_invalid_distribution_parameters_raise() -> None:
    with pytest.raises(ValueError, match="std_s"):
        Normal(0.05, -0.1)
    with pytest.raises(ValueError, match="high_s"):
        Uniform(0.05, 0.01)
    with pytest.raises(ValueError, match="max_s"):
        Constant(0.1, min_s=0.2, max_s=0.1)
    with pytest.raises(ValueError, match="median_s"):
        LogNormal(0.0, 0.3)
    with pytest.raises(ValueError, match="at least one"):
        Empirical([])


def test_empirical_from_file_resamples_with_replacement(tmp_path: Path) -> None:
    (tmp_path / "trace.csv").write_text("rtt_s\n0.010\n0.020\n\n0.060\n", encoding="utf-8")
    path = write(tmp_path, '[defaults]\nuplink = { dist = "empirical", file = "trace.csv" }\n')
    dist = load_impairment(path).link(1, "uplink").delay
    assert isinstance(dist, Empirical)
    assert dist.mean_s == pytest.approx(0.03)
    x = assert_mean_matches(dist)
    assert set(np.unique(x)) == {0.01, 0.02, 0.06}
    assert load_impairment(path).describe()["defaults"]["uplink"]["file"] == "trace.csv"


def test_empirical_inline_samples_and_scaling() -> None:
    imp = ideal_with(downlink={"dist": "empirical", "samples_s": [0.01, 0.03]})
    assert imp.expected_rtt_s(1) == pytest.approx(0.02)
    assert imp.scaled(3.0, 1.0).expected_rtt_s(1) == pytest.approx(0.06)


# --- loss, duplication, reordering ---------------------------------------------------------------


def test_bursty_loss_rate_matches_gilbert_elliott_stationary_value() -> None:
    loss = {"kind": "bursty", "p_enter": 0.05, "p_exit": 0.3, "p_loss_bad": 0.8, "p_loss_good": 0.01}
    link = ideal_with(loss=loss).link(2, "downlink")
    assert isinstance(link.loss, BurstyLoss)
    expected = 0.05 / 0.35 * 0.8 + 0.3 / 0.35 * 0.01
    assert link.loss.loss_rate == pytest.approx(expected)
    r = rng(4)
    lost = np.array([not link.transmit(0.0, r) for _ in range(N)])
    assert float(lost.mean()) == pytest.approx(expected, abs=0.01)
    assert link.stats.lost == int(lost.sum())
    # bursty: a loss makes the next loss far likelier than the average
    after_loss = float(lost[1:][lost[:-1]].mean())
    assert after_loss > 3 * expected


def test_random_loss_is_independent() -> None:
    link = ideal_with(loss={"kind": "random", "p": 0.1}).link(1, "uplink")
    r = rng(5)
    lost = np.array([not link.transmit(0.0, r) for _ in range(N)])
    assert float(lost.mean()) == pytest.approx(0.1, abs=0.005)
    assert float(lost[1:][lost[:-1]].mean()) == pytest.approx(0.1, abs=0.02)


def test_duplication_and_reorder_counts() -> None:
    imp = ideal_with(
        downlink={"dist": "constant", "value_s": 0.01},
        duplicate_p=0.1,
        reorder={"p": 0.2, "extra_s": 0.05},
    )
    link = imp.link(3, "downlink")
    r = rng(6)
    results = [link.transmit(1.0, r) for _ in range(N)]
    copies = [d for res in results for d in res]
    n_dup = sum(len(res) == 2 for res in results)
    n_held = sum(d == pytest.approx(0.06) for d in copies)
    assert all(len(res) in (1, 2) for res in results)
    assert n_dup / N == pytest.approx(0.1, abs=0.005)
    assert n_held / len(copies) == pytest.approx(0.2, abs=0.005)
    assert all(d == pytest.approx(0.01) or d == pytest.approx(0.06) for d in copies)
    assert link.stats.as_dict() == {"sent": N, "lost": 0, "duplicated": n_dup, "reordered": n_held, "degraded": 0}
    assert imp.expected_rtt_s(3) == pytest.approx(0.01 + 2 * 0.2 * 0.05)  # hold-back on both directions


def test_ideal_impairment() -> None:
    imp = Impairment.none()
    r = rng()
    assert all(imp.link(a, d).transmit(t, r) == [0.0] for a in (1, 7) for d in ("downlink", "uplink") for t in (0, 5))
    assert imp.compute_model(1) is None
    assert imp.expected_t_lo_s(1) is None
    assert imp.expected_rtt_s(4) == 0.0
    assert imp.clock_offset_s(2) == 0.0
    json.dumps(imp.describe())


def test_link_objects_are_kept_and_validated() -> None:
    imp = ideal_with(loss={"kind": "bursty", "p_enter": 1.0, "p_exit": 0.5})
    link = imp.link(2, "uplink")
    assert imp.link(2, "uplink") is link
    assert imp.link(2, "downlink") is not link
    link.transmit(0.0, rng())
    assert link.in_bad_state  # p_enter = 1: bad after the first step
    assert imp.link(np.int64(2), "uplink") is link
    imp.reset()
    assert not imp.link(2, "uplink").in_bad_state
    with pytest.raises(ValueError, match="endpoint 0"):
        imp.link(0, "uplink")
    with pytest.raises(ValueError, match="direction"):
        imp.link(1, "sideways")  # type: ignore[arg-type]


# --- schedules -----------------------------------------------------------------------------------


def schedule_impairment(**schedule: object) -> Impairment:
    return Impairment.from_dict(
        {
            "defaults": {
                "downlink": {"dist": "constant", "value_s": 0.01},
                "uplink": {"dist": "constant", "value_s": 0.01},
            },
            "schedule": [schedule],
        }
    )


@pytest.mark.parametrize(
    ("now_s", "active"),
    [(0.0, True), (7.999, True), (8.0, False), (12.0, False), (15.999, False), (16.0, True), (23.9, True),
     (24.0, False), (32.0, True), (1600.0, True), (1608.0, False)],
)
def test_periodic_schedule_windows(now_s: float, active: bool) -> None:
    imp = schedule_impairment(period_s=16.0, duration_s=8.0, delay_scale=2.0)
    assert bool(imp.active_schedules(5, "downlink", now_s)) is active


@pytest.mark.parametrize(
    ("now_s", "active"),
    [(0.0, False), (1.999, False), (2.0, True), (2.149, True), (2.15, False), (2.3, True), (2.6, True),
     (2.75, False), (2.9, True)],
)
def test_schedule_start_and_float_edges(now_s: float, active: bool) -> None:
    # 0.6 % 0.3 is 0.29999999999999993 in binary: the window edge must still be exact
    imp = schedule_impairment(start_s=2.0, period_s=0.3, duration_s=0.15)
    assert bool(imp.active_schedules(1, "uplink", now_s)) is active


def test_one_shot_schedule() -> None:
    imp = schedule_impairment(start_s=10.0, duration_s=5.0)
    assert [bool(imp.active_schedules(1, "uplink", t)) for t in (9.99, 10.0, 14.99, 15.0, 26.0)] == [
        False, True, True, False, False]


def test_schedule_changes_delay_and_loss_only_inside_window_and_for_its_links() -> None:
    imp = schedule_impairment(period_s=16.0, duration_s=8.0, delay_scale=2.0, extra_delay_s=0.05, areas=[5],
                              links=["downlink"])
    r = rng()
    assert imp.link(5, "downlink").transmit(1.0, r) == [pytest.approx(0.07)]
    assert imp.link(5, "downlink").transmit(9.0, r) == [pytest.approx(0.01)]
    assert imp.link(5, "uplink").transmit(1.0, r) == [pytest.approx(0.01)]
    assert imp.link(4, "downlink").transmit(1.0, r) == [pytest.approx(0.01)]
    assert imp.active_schedules(4, "downlink", 1.0) == []
    assert imp.link(5, "downlink").stats.degraded == 1

    lossy = schedule_impairment(period_s=16.0, duration_s=8.0, loss_p=1.0)
    link = lossy.link(1, "uplink")
    assert all(link.transmit(t, r) == [] for t in np.linspace(0.0, 7.99, 50))
    assert all(link.transmit(t, r) == [pytest.approx(0.01)] for t in np.linspace(8.0, 15.99, 50))


def test_overlapping_schedules_compose() -> None:
    imp = Impairment.from_dict(
        {
            "defaults": {"uplink": {"dist": "constant", "value_s": 0.01}},
            "schedule": [
                {"period_s": 10.0, "duration_s": 5.0, "delay_scale": 2.0, "extra_delay_s": 0.01},
                {"start_s": 3.0, "duration_s": 1.0, "delay_scale": 3.0, "extra_delay_s": 0.02},
            ],
        }
    )
    r = rng()
    assert imp.link(1, "uplink").transmit(3.5, r) == [pytest.approx(0.01 * 6 + 0.03)]
    assert imp.link(1, "uplink").transmit(4.5, r) == [pytest.approx(0.01 * 2 + 0.01)]


# --- overrides, determinism, scaling -------------------------------------------------------------


def test_area_overrides_take_precedence_key_by_key() -> None:
    imp = Impairment.from_dict(
        {
            "defaults": {
                "downlink": {"dist": "constant", "value_s": 0.01},
                "uplink": {"dist": "constant", "value_s": 0.02},
                "loss": {"kind": "bursty", "p_enter": 0.1, "p_exit": 0.5},
                "compute": {"dist": "normal", "mean_s": 0.05, "std_s": 0.0},
                "clock_offset_s": 0.001,
            },
            "areas": {"3": {"downlink": {"dist": "uniform", "low_s": 0.04, "high_s": 0.06},
                            "loss": {"kind": "random", "p": 0.0}, "clock_offset_s": -0.02}},
        }
    )
    assert isinstance(imp.link(3, "downlink").delay, Uniform)
    assert imp.link(3, "uplink").delay == Constant(0.02)  # not overridden: the default
    assert imp.link(3, "downlink").loss.loss_rate == 0.0  # the whole loss key is replaced
    assert imp.link(2, "downlink").delay == Constant(0.01)
    assert isinstance(imp.link(2, "downlink").loss, BurstyLoss)
    assert imp.clock_offset_s(3) == -0.02
    assert imp.clock_offset_s(1) == 0.001
    assert imp.expected_t_lo_s(3) == imp.expected_t_lo_s(9) == 0.05
    assert imp.expected_rtt_s(3) == pytest.approx(0.07)
    assert imp.expected_rtt_s(2) == pytest.approx(0.03)


def test_same_seed_same_run_different_seed_different_run() -> None:
    def run(seed: int) -> list[list[float]]:
        imp = load_impairment(CONFIGS / "cover-cycle.toml")
        r = rng(seed)
        return [imp.link(1 + i % 5, "downlink" if i % 2 else "uplink").transmit(i * 0.1, r) for i in range(2000)]

    assert run(11) == run(11)
    assert run(11) != run(12)


def test_fixed_randomness_per_datagram_gives_common_random_numbers() -> None:
    # two impairments that differ only in a probability see the same delays for the same datagram
    base = {"downlink": {"dist": "lognormal", "median_s": 0.03, "sigma": 0.3}}
    a = ideal_with(**base).link(1, "downlink")
    b = ideal_with(**base, duplicate_p=0.5).link(1, "downlink")
    ra, rb = rng(9), rng(9)
    for _ in range(200):
        assert a.transmit(0.0, ra)[0] == b.transmit(0.0, rb)[0]


def test_scaled_multiplies_delays_and_compute() -> None:
    imp = load_impairment(CONFIGS / "cover-cycle.toml")
    s = imp.scaled(2.0, 0.5)
    for area in range(1, 6):
        assert s.expected_rtt_s(area) == pytest.approx(2.0 * imp.expected_rtt_s(area))
        assert s.expected_t_lo_s(area) == pytest.approx(0.5 * imp.expected_t_lo_s(area))
        assert s.clock_offset_s(area) == imp.clock_offset_s(area)
        assert s.link(area, "uplink").loss == imp.link(area, "uplink").loss
    assert s.schedules[0].extra_delay_s == pytest.approx(2.0 * imp.schedules[0].extra_delay_s)
    assert s.schedules[0].delay_scale == imp.schedules[0].delay_scale
    x = s.link(5, "downlink").delay.samples(rng(), N)
    assert float(x.mean()) == pytest.approx(2.0 * imp.link(5, "downlink").delay.mean_s, rel=0.01)
    twice = s.scaled(1.5, 4.0)
    assert (twice.rtt_scale, twice.tlo_scale) == (3.0, 2.0)
    assert twice.describe()["rtt_scale"] == 3.0
    assert imp.expected_rtt_s(5) == pytest.approx(0.0644, abs=1e-3)  # the original is untouched
    for bad in (0.0, -1.0, math.inf, math.nan):
        with pytest.raises(ValueError, match="rtt_scale"):
            imp.scaled(bad, 1.0)


def test_describe_is_json() -> None:
    imp = load_impairment(CONFIGS / "cover-cycle.toml")
    d = json.loads(json.dumps(imp.describe()))
    assert d["defaults"]["downlink"]["dist"] == "lognormal"
    assert d["areas"]["5"]["compute"]["mean_s"] == 0.12
    assert d["schedules"][0]["period_s"] == 16.0
    assert d["schedules"][0]["name"] == "covered"


# --- error messages ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("text", "field", "value"),
    [
        ('[defaults]\ndownlink = { dist = "gamma", k = 2 }\n', "defaults.downlink.dist", "gamma"),
        ('[areas.5]\ncompute = { dist = "normal", mean_s = 0.1, std_s = -0.005 }\n', "areas.5.compute.std_s", "-0.005"),
        ('[defaults]\nuplink = { dist = "constant", value_s = 0.01, jitter_s = 0.1 }\n', "defaults.uplink.jitter_s",
         "0.1"),
        ("[defaults]\nduplicate_pp = 0.1\n", "defaults.duplicate_pp", "0.1"),
        ("[default]\nduplicate_p = 0.1\n", "default", "duplicate_p"),
        ('[defaults]\nloss = { kind = "sometimes", p = 0.1 }\n', "defaults.loss.kind", "sometimes"),
        ('[defaults]\nloss = { kind = "random", p = 1.5 }\n', "defaults.loss.p", "1.5"),
        ('[defaults]\ndownlink = { dist = "lognormal", median_s = 0.03, mean_s = 0.04, sigma = 0.3 }\n',
         "defaults.downlink", "median_s"),
        ('[defaults]\ndownlink = { dist = "uniform", low_s = 0.05, high_s = 0.01 }\n', "defaults.downlink.high_s",
         "0.01"),
        ('[defaults]\ndownlink = { dist = "normal", mean_s = 0.1, std_s = 0.0, min_s = 0.2, max_s = 0.1 }\n',
         "defaults.downlink.max_s", "0.1"),
        ("[defaults]\nduplicate_p = true\n", "defaults.duplicate_p", "True"),
        ('[defaults]\nreorder = { p = "0.1" }\n', "defaults.reorder.p", "'0.1'"),
        ('[defaults]\ndownlink = { median_s = 0.03 }\n', "defaults.downlink", "dist"),
        ("[areas.0]\nclock_offset_s = 0.1\n", "areas.0", "0"),
        ("[areas.x]\nclock_offset_s = 0.1\n", "areas.x", "x"),
        ("[[schedule]]\nperiod_s = 4.0\nduration_s = 8.0\n", "schedule.0.duration_s", "8.0"),
        ("[[schedule]]\nduration_s = 8.0\nlinks = ['sidelink']\n", "schedule.0.links.0", "sidelink"),
        ("[defaults]\nclock_offset_s = nan\n", "defaults.clock_offset_s", "nan"),
        ('[defaults]\nuplink = { dist = "empirical", file = "missing.csv" }\n', "defaults.uplink.file", "missing.csv"),
    ],
)
def test_error_messages_name_file_field_and_value(tmp_path: Path, text: str, field: str, value: str) -> None:
    path = write(tmp_path, text)
    with pytest.raises(ImpairmentError) as info:
        load_impairment(path)
    message = str(info.value)
    assert "\n" not in message
    assert message.startswith(f"{path}: "), message
    assert field in message, message
    assert value in message, message


def test_error_messages_for_files(tmp_path: Path) -> None:
    missing = tmp_path / "nope.toml"
    with pytest.raises(ImpairmentError, match=r"nope\.toml: cannot read"):
        load_impairment(missing)
    broken = write(tmp_path, "[defaults\n")
    with pytest.raises(ImpairmentError, match=r"imp\.toml: not valid TOML"):
        load_impairment(broken)
    (tmp_path / "bad.csv").write_text("seconds\n0.01\nfast\n", encoding="utf-8")
    path = write(tmp_path, '[defaults]\ndownlink = { dist = "empirical", file = "bad.csv" }\n', "trace.toml")
    with pytest.raises(ImpairmentError) as info:
        load_impairment(path)
    assert str(info.value).startswith(f"{path}: defaults.downlink.file: ")
    assert "bad.csv" in str(info.value) and "line 3" in str(info.value) and "fast" in str(info.value)
    (tmp_path / "two.csv").write_text("0.01,0.02\n", encoding="utf-8")
    path = write(tmp_path, '[defaults]\ndownlink = { dist = "empirical", file = "two.csv" }\n', "two.toml")
    with pytest.raises(ImpairmentError, match="one column"):
        load_impairment(path)


def test_from_dict_errors_name_the_source() -> None:
    with pytest.raises(ImpairmentError, match=r"^case\.toml \[sim\]: defaults\.uplink\.sigma"):
        Impairment.from_dict({"defaults": {"uplink": {"dist": "lognormal", "median_s": 0.1, "sigma": -1}}},
                             source="case.toml [sim]")
    with pytest.raises(ImpairmentError, match=r"^impairment: defaults\.uplink\.dist"):
        Impairment.from_dict({"defaults": {"uplink": {"dist": "weibull"}}})


# --- the shipped calibrations ---------------------------------------------------------------------


def d_samples(imp: Impairment, area: int, now_s: float, n: int = 40_000, seed: int = 2) -> np.ndarray:
    """D = downlink + uplink + Tlo of delivered round trips, sampled through the link models."""
    r = rng(seed)
    down, up, tlo = imp.link(area, "downlink"), imp.link(area, "uplink"), imp.compute_model(area)
    assert tlo is not None
    out = []
    for _ in range(n):
        dd, du, t = down.transmit(now_s, r), up.transmit(now_s, r), tlo.sample(r)
        if dd and du:
            out.append(dd[0] + du[0] + t)
    return np.array(out)


def test_paper_lte_calibration() -> None:
    imp = load_impairment(CONFIGS / "paper-lte.toml")
    assert imp.schedules == ()
    means = {a: imp.expected_rtt_s(a) + imp.expected_t_lo_s(a) for a in range(1, 6)}
    assert max(means, key=means.__getitem__) == 5  # the largest area is the slowest
    assert 0.06 <= imp.expected_rtt_s(5) <= 0.14
    assert 0.115 <= imp.expected_t_lo_s(5) <= 0.13
    # compute time grows with area size (assumed sizes 25, 10, 20, 30, 45 buses)
    t_lo = [imp.expected_t_lo_s(a) for a in (2, 3, 1, 4, 5)]
    assert t_lo == sorted(t_lo)
    d = d_samples(imp, 5, now_s=3.0)
    below = {thr: float((d < thr).mean()) for thr in (0.10, 0.15, 0.20, 0.25, 0.30)}
    assert below[0.10] < 0.01
    assert below[0.15] < 0.05
    assert 0.80 <= below[0.20] <= 0.90  # the paper: LU 83.72 % for the largest area at 0.20 s
    assert below[0.25] > 0.98
    assert below[0.30] > 0.995
    assert float(d.mean()) == pytest.approx(means[5], rel=0.01)  # the model's means agree with sampling
    assert d.size > 0.98 * 40_000  # round-trip loss well under 2 %


def test_cover_cycle_calibration() -> None:
    imp = load_impairment(CONFIGS / "cover-cycle.toml")
    base = load_impairment(CONFIGS / "paper-lte.toml")
    # same regime outside the schedule (the files are kept in step by hand)
    assert {k: v for k, v in imp.describe().items() if k in ("defaults", "areas")} == {
        k: v for k, v in base.describe().items() if k in ("defaults", "areas")}
    assert len(imp.schedules) == 1
    covered = imp.schedules[0]
    assert (covered.period_s, covered.duration_s, covered.start_s) == (16.0, 8.0, 0.0)
    assert covered.areas is None and covered.links is None
    assert [bool(imp.active_schedules(5, "uplink", t)) for t in (0.5, 7.9, 8.1, 15.9, 16.1)] == [
        True, True, False, False, True]

    d_cov = d_samples(imp, 5, now_s=4.0)
    assert float((d_cov < 0.20).mean()) < 0.3  # a static 0.20 s loses most updates while covered
    assert float((d_cov < 0.30).mean()) > 0.95  # about 0.3 s still holds
    d_open = d_samples(imp, 5, now_s=12.0)
    assert 0.80 <= float((d_open < 0.20).mean()) <= 0.90
    assert float(d_cov.mean()) > float(d_open.mean()) + 0.03
    assert float(d_cov.std()) > float(d_open.std())  # more variable, not just longer
