"""Threshold policies: exact thresholds, the dynamic batch update, fit files, specs and the registry."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

import extods.policy as policy_pkg
from extods.policy import (
    DelaySample,
    DynamicThreshold,
    ThresholdPolicy,
    available_policies,
    make_policy,
    parse_policy_spec,
    policy_from_spec,
    register_policy,
)


def sample(area: int, k: int, rtt_s: float, t_lo_s: float, on_time: bool = True) -> DelaySample:
    return DelaySample(
        area=area,
        iteration=k,
        rtt_s=rtt_s,
        t_lo_s=t_lo_s,
        d_s=rtt_s + t_lo_s,
        dd_s=None,
        du_s=None,
        on_time=on_time,
    )


def p90_of_5(values: list[float]) -> float:
    """numpy's linear 90th percentile of five values, by hand: position 0.9 * 4 = 3.6."""
    v = sorted(values)
    return v[3] + 0.6 * (v[4] - v[3])


# Batch used by the dynamic tests, iterations k0..k0+4. Area 0 has the largest single sample (1.0 s
# at offset 2) but area 1 has the largest mean D (0.306 s vs 0.24 s), so A_max is area 1.
AREA1 = [(0.10, 0.20), (0.14, 0.17), (0.08, 0.21), (0.12, 0.19), (0.20, 0.12)]
AREA0 = [(0.02, 0.03), (0.02, 0.03), (0.50, 0.50), (0.02, 0.03), (0.02, 0.03)]
AREA2 = [(0.01, 0.01)] * 5
# 1.27 * p90(rtt of area 1) + 0.92 * p90(t_lo of area 1), sorted rtt 0.08 0.10 0.12 0.14 0.20 and
# t_lo 0.12 0.17 0.19 0.20 0.21
EXPECTED_THR = 1.27 * (0.14 + 0.6 * (0.20 - 0.14)) + 0.92 * (0.20 + 0.6 * (0.21 - 0.20))
# what the wrong choice (the area with the largest single sample) would give
WRONG_THR = 1.27 * (0.02 + 0.6 * (0.50 - 0.02)) + 0.92 * (0.03 + 0.6 * (0.50 - 0.03))


def feed_batch(policy: ThresholdPolicy, k0: int, *, end_last: bool = True) -> list[float]:
    """Run iterations k0..k0+4 with the batch above; return the thresholds asked for."""
    thresholds = []
    for i in range(5):
        k = k0 + i
        thresholds.append(policy.threshold_s(k))
        for area, rows in ((0, AREA0), (1, AREA1), (2, AREA2)):
            rtt, tlo = rows[i]
            # area 1's last update is late: still measured and counted
            policy.observe(sample(area, k, rtt, tlo, on_time=not (area == 1 and i == 4)))
        if i < 4 or end_last:
            policy.iteration_ended(k)
    return thresholds


def test_hand_computation_is_what_the_test_claims() -> None:
    assert abs(EXPECTED_THR - 0.41304) < 1e-12
    assert p90_of_5([r for r, _ in AREA1]) == pytest.approx(0.176, abs=1e-12)
    assert abs(WRONG_THR - EXPECTED_THR) > 0.1


def test_wait_all_returns_ceiling() -> None:
    p = make_policy("wait-all")
    assert [p.threshold_s(k) for k in range(3)] == [30.0, 30.0, 30.0]
    p.observe(sample(0, 0, 5.0, 5.0))
    p.observe_lost(1, 0)
    p.iteration_ended(0)
    assert p.threshold_s(1) == 30.0
    assert policy_from_spec("wait-all:60").threshold_s(0) == 60.0
    assert p.describe() == {"name": "wait-all", "ceiling_s": 30.0}


def test_static_returns_its_threshold_whatever_it_observes() -> None:
    p = policy_from_spec("static:0.20")
    feed_batch(p, 0)
    assert [p.threshold_s(k) for k in range(5, 12)] == [0.2] * 7
    assert p.describe() == {"name": "static", "threshold_s": 0.2}


def test_dynamic_updates_after_batch_from_a_max_percentiles() -> None:
    p = make_policy("dynamic")
    assert isinstance(p, DynamicThreshold)
    before = feed_batch(p, 0, end_last=False)
    assert before == [0.2] * 5  # no change inside the batch, even after iteration_ended(3)
    p.iteration_ended(4)
    thr = p.threshold_s(5)
    assert thr == pytest.approx(EXPECTED_THR, abs=1e-12)
    assert p.history == [(0, 0.2), (5, thr)]
    (update,) = p.updates
    assert (update.batch, update.first_iteration, update.applies_from, update.area) == (0, 0, 5, 1)
    assert update.n_samples == 5
    assert update.rtt_p_s == pytest.approx(p90_of_5([r for r, _ in AREA1]), abs=1e-12)
    assert update.t_lo_p_s == pytest.approx(p90_of_5([t for _, t in AREA1]), abs=1e-12)


def test_dynamic_batches_count_from_first_iteration_seen() -> None:
    p = DynamicThreshold(thr0_s=0.3, batch=5)
    thresholds = feed_batch(p, 10, end_last=False)
    assert thresholds == [0.3] * 5
    assert p.first_iteration == 10
    assert p.threshold_s(14) == 0.3  # iteration_ended(14) not yet called
    p.iteration_ended(14)
    assert p.threshold_s(15) == pytest.approx(EXPECTED_THR, abs=1e-12)
    assert p.history[0] == (10, 0.3)
    assert p.history[1][0] == 15


def test_dynamic_empty_batch_keeps_threshold_and_late_samples_rules() -> None:
    p = DynamicThreshold(thr0_s=0.2, batch=5, max_s=0.5)
    feed_batch(p, 0)
    thr1 = p.threshold_s(5)
    # batch 1 (iterations 5..9): every update lost; a late sample for closed batch 0 is ignored
    for k in range(5, 10):
        assert p.threshold_s(k) == thr1
        p.observe_lost(0, k)
        if k == 6:
            p.observe(sample(1, 3, 9.0, 9.0, on_time=False))
        p.iteration_ended(k)
    assert p.late_ignored == 1
    assert p.lost == 5
    assert p.threshold_s(10) == thr1
    assert len(p.updates) == 1
    assert p.history == [(0, 0.2), (5, thr1)]
    # batch 2 (10..14): area 2's iteration-11 update arrives after iteration 12 ended; still counted.
    # Only area 2 reports, with rtt 0.3 and t_lo 0.4 -> 1.27*0.3 + 0.92*0.4 = 0.749, clipped to 0.5
    for k in range(10, 15):
        p.threshold_s(k)
        if k != 11:
            p.observe(sample(2, k, 0.3, 0.4))
        if k == 12:
            p.observe(sample(2, 11, 0.3, 0.4, on_time=False))
        p.iteration_ended(k)
    assert p.updates[-1].n_samples == 5
    assert p.updates[-1].area == 2
    assert p.threshold_s(15) == 0.5
    assert p.history[-1] == (15, 0.5)


def test_dynamic_min_clip_percentile_and_repeated_sample() -> None:
    p = DynamicThreshold(thr0_s=0.2, batch=2, percentile=50, alpha=1.0, beta=1.0, min_s=0.15)
    p.threshold_s(0)
    p.observe(sample(0, 0, 0.01, 0.02))
    p.observe(sample(0, 0, 0.05, 0.06))  # same (area, iteration): replaces the first
    p.iteration_ended(0)
    p.observe(sample(0, 1, 0.03, 0.04))
    p.iteration_ended(1)
    # median of rtt {0.05, 0.03} = 0.04, of t_lo {0.06, 0.04} = 0.05 -> 0.09, clipped up to 0.15
    assert p.updates[-1].rtt_p_s == pytest.approx(0.04, abs=1e-12)
    assert p.updates[-1].t_lo_p_s == pytest.approx(0.05, abs=1e-12)
    assert p.threshold_s(2) == 0.15


def test_dynamic_tie_on_mean_picks_lowest_area() -> None:
    p = DynamicThreshold(batch=1, alpha=1.0, beta=0.0)
    p.threshold_s(0)
    p.observe(sample(3, 0, 0.25, 0.05))  # D 0.30
    p.observe(sample(1, 0, 0.10, 0.20))  # D 0.30
    p.iteration_ended(0)
    assert p.updates[-1].area == 1
    assert p.threshold_s(1) == pytest.approx(0.10, abs=1e-12)


def test_dynamic_skipped_iteration_ends_close_every_full_batch() -> None:
    p = DynamicThreshold(batch=2, alpha=1.0, beta=0.0)
    p.threshold_s(0)
    p.observe(sample(0, 1, 0.3, 0.0))
    p.observe(sample(0, 3, 0.4, 0.0))
    p.iteration_ended(4)  # closes batches 0 (0..1) and 1 (2..3), not 2 (4..5)
    assert [u.batch for u in p.updates] == [0, 1]
    assert p.threshold_s(5) == pytest.approx(0.4, abs=1e-12)
    assert p.history == [(0, 0.2), (5, pytest.approx(0.4, abs=1e-12))]


def test_dynamic_fit_file_overrides_alpha_beta(tmp_path: Path) -> None:
    fit = tmp_path / "fit.json"
    fit.write_text(json.dumps({"alpha": 2.0, "beta": 0.5, "r2_train": 0.99}), encoding="utf-8")
    p = policy_from_spec(f"dynamic:alpha=9,fit_file={fit}")
    assert isinstance(p, DynamicThreshold)
    assert (p.alpha, p.beta) == (2.0, 0.5)
    feed_batch(p, 0)
    expected = 2.0 * (0.14 + 0.6 * (0.20 - 0.14)) + 0.5 * (0.20 + 0.6 * (0.21 - 0.20))
    assert p.threshold_s(5) == pytest.approx(expected, abs=1e-12)
    described = p.describe()
    assert described["alpha"] == 2.0 and described["beta"] == 0.5 and described["fit_file"] == str(fit)


@pytest.mark.parametrize(
    ("content", "pattern"),
    [
        (None, r"cannot read"),
        ("{not json", r"not valid JSON"),
        ('{"alpha": 1.2}', r"key 'beta'"),
        ('{"alpha": "abc", "beta": 1}', r"key 'alpha'.*'abc'"),
        ('{"alpha": NaN, "beta": 1}', r"key 'alpha': input should be a finite number"),
        ("[1, 2]", r"JSON object with keys alpha and beta"),
    ],
)
def test_bad_fit_file_gives_one_line_naming_file(tmp_path: Path, content: str | None, pattern: str) -> None:
    fit = tmp_path / "fit.json"
    if content is not None:
        fit.write_text(content, encoding="utf-8")
    with pytest.raises(ValueError, match=pattern) as info:
        make_policy("dynamic", fit_file=str(fit))
    message = str(info.value)
    assert str(fit) in message
    assert "\n" not in message


@pytest.mark.parametrize(
    ("spec", "expected"),
    [
        ("wait-all", ("wait-all", {})),
        ("wait-all:45", ("wait-all", {"ceiling_s": 45.0})),
        ("static:0.20", ("static", {"threshold_s": 0.2})),
        (" static : 0.25 ", ("static", {"threshold_s": 0.25})),
        ("dynamic", ("dynamic", {})),
        (
            "dynamic:thr0=0.2,batch=5,alpha=1.27",
            ("dynamic", {"thr0_s": 0.2, "batch": 5, "alpha": 1.27}),
        ),
        ("dynamic:max=2,min_s=0.1,percentile=95", ("dynamic", {"max_s": 2.0, "min_s": 0.1, "percentile": 95.0})),
    ],
)
def test_parse_policy_spec(spec: str, expected: tuple[str, dict[str, object]]) -> None:
    name, params = parse_policy_spec(spec)
    assert (name, params) == expected
    assert type(params.get("batch", 0)) is int
    make_policy(name, **params)  # every accepted spec builds (static has its required value)


@pytest.mark.parametrize(
    ("spec", "pattern"),
    [
        ("", r"available: dynamic, dynamic-guarded, static, wait-all"),
        ("nope", r"unknown threshold policy 'nope'; available: .*dynamic, dynamic-guarded, static, wait-all"),
        ("static", r"needs threshold_s; accepted: threshold_s \(required\)"),
        ("static:", r"nothing after ':'"),
        ("static:abc", r"threshold_s='abc' is not a number; accepted: threshold_s"),
        ("static:0", r"threshold_s must be > 0"),
        ("static:-0.1", r"threshold_s must be > 0"),
        ("static:inf", r"finite"),
        ("static:0.2,0.3", r"needs KEY=VALUE"),
        ("dynamic:gamma=1", r"unknown parameter 'gamma'; accepted: thr0_s=0.2, batch=5, percentile=90.0"),
        ("dynamic:batch=2.5", r"batch='2.5' is not an integer"),
        ("dynamic:batch=0", r"batch must be an integer >= 1"),
        ("dynamic:alpha=1,alpha=2", r"sets alpha twice"),
        ("dynamic:percentile=101", r"percentile must be in \[0, 100\]"),
        ("dynamic:thr0=40", r"thr0_s=40.0 is outside \[min_s, max_s\]"),
        ("dynamic:min_s=0.5,max_s=0.4", r"need 0 <= min_s <= max_s"),
        ("wait-all:0", r"ceiling_s must be > 0"),
    ],
)
def test_bad_specs_give_one_line_value_errors(spec: str, pattern: str) -> None:
    with pytest.raises(ValueError, match=pattern) as info:
        policy_from_spec(spec)
    assert "\n" not in str(info.value)


def test_make_policy_keywords() -> None:
    p = make_policy("dynamic", thr0=0.3, batch="4", alpha=1.0)
    assert isinstance(p, DynamicThreshold)
    assert (p.thr0_s, p.batch, p.alpha) == (0.3, 4, 1.0)
    with pytest.raises(ValueError, match="unknown parameter 'thr'"):
        make_policy("static", thr=0.2)
    with pytest.raises(ValueError, match="given twice"):
        make_policy("dynamic", thr0=0.3, thr0_s=0.4)
    with pytest.raises(ValueError, match="must be a number"):
        make_policy("static", threshold_s=[0.2])


def test_every_policy_describes_itself_as_json() -> None:
    for name in ("wait-all", "static", "dynamic"):
        params = {"threshold_s": 0.2} if name == "static" else {}
        d = make_policy(name, **params).describe()
        assert d["name"] == name
        assert json.loads(json.dumps(d)) == d


def test_fresh_instance_per_make_policy() -> None:
    a, b = make_policy("dynamic"), make_policy("dynamic")
    feed_batch(a, 0)
    assert a.threshold_s(5) != b.threshold_s(5)


def test_custom_policy_registers_and_is_built_from_a_spec() -> None:
    @register_policy
    class EveryOther(ThresholdPolicy):
        """Test plug-in: alternates between two windows, counts what it is told."""

        name = "test-every-other"

        def __init__(self, even_s: float, odd_s: float = 0.5, verbose: bool = False, label: str = "x") -> None:
            self.even_s, self.odd_s, self.verbose, self.label = even_s, odd_s, verbose, label
            self.seen = 0

        def threshold_s(self, k: int) -> float:
            return self.even_s if k % 2 == 0 else self.odd_s

        def observe(self, sample: DelaySample) -> None:
            self.seen += 1

    assert "test-every-other" in available_policies()
    name, params = parse_policy_spec("test-every-other:0.1,odd=0.3,verbose=yes,label=abc")
    assert params == {"even_s": 0.1, "odd_s": 0.3, "verbose": True, "label": "abc"}
    p = make_policy(name, **params)
    assert isinstance(p, EveryOther)
    assert [p.threshold_s(k) for k in range(4)] == [0.1, 0.3, 0.1, 0.3]
    p.observe(sample(0, 0, 0.1, 0.1))
    p.observe_lost(1, 0)  # default hooks exist and do nothing
    p.iteration_ended(0)
    assert p.seen == 1
    assert p.describe() == {"name": name, "even_s": 0.1, "odd_s": 0.3, "verbose": True, "label": "abc"}
    with pytest.raises(ValueError, match=r"verbose='maybe' is not true/false"):
        parse_policy_spec("test-every-other:0.1,verbose=maybe")
    with pytest.raises(ValueError, match=r"needs even_s"):
        policy_from_spec("test-every-other:odd=0.2")

    class Impostor(ThresholdPolicy):
        name = "test-every-other"

        def threshold_s(self, k: int) -> float:
            return 1.0

    with pytest.raises(ValueError, match="already registered"):
        register_policy(Impostor)


@pytest.mark.parametrize("bad_name", ["", "Upper", "a:b", "a,b", "a b"])
def test_register_rejects_bad_names(bad_name: str) -> None:
    cls = type("Bad", (ThresholdPolicy,), {"name": bad_name, "threshold_s": lambda self, k: 1.0})
    with pytest.raises(ValueError, match="name must be"):
        register_policy(cls)


def test_register_rejects_non_policies() -> None:
    with pytest.raises(ValueError, match="not a ThresholdPolicy"):
        register_policy(dict)  # type: ignore[type-var]


def test_module_docstring_plugin_example_works() -> None:
    doc = policy_pkg.__doc__ or ""
    blocks = re.findall(r"::\n\n((?:    .*\n|\n)+)", doc)
    example = next(b for b in blocks if "register_policy" in b)
    code = "\n".join(line[4:] for line in example.splitlines())
    namespace: dict[str, object] = {}
    exec(compile(code, "extods.policy docstring", "exec"), namespace)
    p = policy_from_spec("median2:factor=3")
    assert p.threshold_s(0) == 0.2
    for d_s in (0.1, 0.3, 0.2):
        p.observe(sample(0, 0, d_s, 0.0))
    assert p.threshold_s(1) == pytest.approx(0.6, abs=1e-12)


def test_delay_sample_refuses_non_finite_times() -> None:
    with pytest.raises(ValueError, match="rtt_s"):
        DelaySample(area=0, iteration=1, rtt_s=float("nan"), t_lo_s=0.1, d_s=0.2, dd_s=None, du_s=None, on_time=True)
