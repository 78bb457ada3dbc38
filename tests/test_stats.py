"""Bootstrap intervals, McNemar's exact test and their use in the reward-model evaluators."""

import math

import numpy as np
import pytest

from sarm_jax import stats
from sarm_jax.reward.evaluators.demo_mse import demo_mse, demo_mse_report, linear_curve
from sarm_jax.reward.evaluators.rollouts import (
    EvaluationError, classify_rollouts, labels_from_summaries, paired_comparison, rho_interval, rollout_report,
    rollout_score, rollout_summaries,
)


def test_mcnemar_exact_known_values():
    # b = 1, c = 9: p = 2 * (C(10,0) + C(10,1)) / 2^10 = 22 / 1024
    a = [True] * 1 + [False] * 9 + [True] * 5
    b = [False] * 1 + [True] * 9 + [True] * 5
    r = stats.mcnemar_exact(a, b)
    assert (r["b"], r["c"]) == (1, 9) and r["p"] == 0.021484375
    assert stats.mcnemar_exact(b, a)["p"] == 0.021484375  # symmetric
    assert stats.mcnemar_exact([1, 0, 1], [1, 0, 1]) == {"b": 0, "c": 0, "p": 1.0}  # never disagree
    assert stats.mcnemar_exact([1, 0], [0, 1])["p"] == 1.0  # b = c = 1: capped at 1
    # b = 0, c = 6: 2 / 64
    assert stats.mcnemar_exact([0] * 6, [1] * 6)["p"] == pytest.approx(2 / 64)
    # thousands of disagreements: exact arithmetic, no overflow
    big = stats.mcnemar_exact([1] * 1500 + [0] * 1600, [0] * 1500 + [1] * 1600)
    assert (big["b"], big["c"]) == (1500, 1600) and 0.05 < big["p"] < 0.1


def test_mcnemar_rejects_bad_input():
    with pytest.raises(ValueError, match="equally long 1-D"):
        stats.mcnemar_exact([1, 0], [1])
    with pytest.raises(ValueError, match="booleans"):
        stats.mcnemar_exact([0.5, 1], [1, 1])


def test_bootstrap_mean_of_a_constant_is_the_constant():
    lo, hi = stats.bootstrap_mean_interval(np.full(7, 0.25), n_resamples=200, seed=3)
    assert lo == pytest.approx(0.25) and hi == pytest.approx(0.25)


def test_bootstrap_mean_is_deterministic_and_brackets_the_mean():
    v = np.arange(20.0)
    a = stats.bootstrap_mean_interval(v, n_resamples=500, seed=1)
    assert a == stats.bootstrap_mean_interval(v, n_resamples=500, seed=1)
    assert a != stats.bootstrap_mean_interval(v, n_resamples=500, seed=2)
    assert a[0] < 9.5 < a[1]
    # the normal-theory half width of a mean of 0..19 is 1.96 * 5.77 / sqrt(20) = 2.53
    assert (a[1] - a[0]) / 2 == pytest.approx(2.53, rel=0.15)


def test_weighted_bootstrap_is_the_pooled_mean():
    # episode MSEs weighted by frame counts: the mean is the per-frame (pooled) MSE
    per_ep, frames = np.array([0.0, 1.0]), np.array([1.0, 3.0])
    lo, hi = stats.bootstrap_mean_interval(per_ep, frames, n_resamples=2000, seed=0)
    assert lo == 0.0 and hi == 1.0  # resamples of one episode only reach both ends
    with pytest.raises(ValueError, match="weights must be 2 non-negative"):
        stats.bootstrap_mean_interval(per_ep, [1.0, -1.0])
    with pytest.raises(ValueError, match="at least one value"):
        stats.bootstrap_mean_interval([])
    with pytest.raises(ValueError, match="level must be in"):
        stats.bootstrap_mean_interval([1.0], level=1.5)


def test_bootstrap_interval_coverage():
    # 95% intervals for the mean of 30 normal draws cover the true mean in roughly 95% of trials
    rng = np.random.default_rng(0)
    hits = 0
    for trial in range(200):
        x = rng.normal(1.0, 2.0, 30)
        lo, hi = stats.bootstrap_mean_interval(x, n_resamples=400, seed=trial)
        hits += lo <= 1.0 <= hi
    assert 0.88 <= hits / 200 <= 0.99


def test_stratified_bootstrap_keeps_each_stratum_count():
    strata = np.array(["a"] * 3 + ["b"] * 5)
    seen = []

    def stat(idx):
        seen.append(idx.copy())
        return float(idx.size)

    assert stats.stratified_bootstrap(stat, strata, n_resamples=50, seed=0) == (8.0, 8.0)
    for idx in seen:
        assert np.sum(strata[idx] == "a") == 3 and np.sum(strata[idx] == "b") == 5
    with pytest.raises(ValueError, match="non-empty 1-D"):
        stats.stratified_bootstrap(stat, [])


def _curves(kind, n, rng):
    t = np.linspace(0, 1, 60)
    if kind == "SE":
        return [t for _ in range(n)]
    level = 0.5 if kind == "PSE" else 0.1
    return [np.full(60, level) + rng.uniform(-0.02, 0.02) for _ in range(n)]


def test_rho_interval_of_a_perfect_separation_is_one():
    rng = np.random.default_rng(0)
    curves = _curves("SE", 4, rng) + _curves("PSE", 4, rng) + _curves("FE", 4, rng)
    truth = ["SE"] * 4 + ["PSE"] * 4 + ["FE"] * 4
    assert rho_interval(curves, truth, n_resamples=200) == (1.0, 1.0)


def test_rho_interval_recomputes_xi_per_resample():
    # the interval is that of classifying every stratified resample afresh as a new evaluation
    # set (xi its own median), here with overlapping PSE and FE levels so rho varies by draw
    rng = np.random.default_rng(1)
    curves = _curves("SE", 6, rng) + [np.full(30, rng.uniform(0.2, 0.4)) for _ in range(12)]
    truth = ["SE"] * 6 + ["PSE"] * 6 + ["FE"] * 6
    is_se, mean = rollout_summaries(curves)
    assert labels_from_summaries(is_se, mean) == classify_rollouts(curves)
    lo, hi = rho_interval(curves, truth, n_resamples=300, seed=4)
    brute = stats.stratified_bootstrap(
        lambda idx: rollout_score(classify_rollouts([curves[i] for i in idx]), [truth[i] for i in idx]),
        truth, n_resamples=300, seed=4)
    assert (lo, hi) == brute
    assert -1.0 <= lo < hi <= 1.0
    assert rho_interval(curves, truth, n_resamples=300, seed=4) == (lo, hi)  # deterministic
    with pytest.raises(EvaluationError, match="equally many"):
        rho_interval(curves, truth[:-1])


def test_rollout_report_has_interval_counts_and_pairs():
    rng = np.random.default_rng(2)
    curves = _curves("SE", 3, rng) + _curves("PSE", 3, rng) + _curves("FE", 3, rng)
    truth = ["SE"] * 3 + ["PSE"] * 3 + ["FE"] * 3
    r = rollout_report(curves, truth, n_resamples=100)
    assert r["rho"] == 1.0 and (r["rho_lo"], r["rho_hi"]) == (1.0, 1.0)
    assert [r[f"{c}_total"] for c in ("SE", "PSE", "FE")] == [3, 3, 3]
    assert r["correct"] == [True] * 9
    lo, hi = r["SE_rate_interval"]
    assert (lo, hi) == pytest.approx(stats.wilson_interval(3, 3))
    # a second model that calls every PSE an FE and vice versa
    swapped = curves[:3] + curves[6:] + curves[3:6]
    r2 = rollout_report(swapped, truth, n_resamples=100)
    assert r2["rho"] == pytest.approx(-3 / 9)
    cmp = paired_comparison(r, r2)
    assert (cmp["b"], cmp["c"]) == (6, 0) and cmp["p"] == pytest.approx(2 / 64)
    with pytest.raises(EvaluationError, match="differ in 'truth'"):
        paired_comparison({**r, "truth": truth}, {**r2, "truth": truth[::-1]})


def test_demo_mse_report_values_and_baselines():
    truth = [np.linspace(0, 1, 5), np.linspace(0, 1, 3)]
    report = demo_mse_report(truth, truth, n_resamples=100)
    assert report["demo_mse"] == 0.0 and report["demo_mse_lo"] == 0.0 and report["demo_mse_hi"] == 0.0
    assert report["linear_demo_mse"] == 0.0  # the truth is linear here
    # constant 0.5 against 0..1 in 5 and 3 frames: per episode 0.625/5 and 0.5/3
    per_ep = np.array([0.625 / 5, 0.5 / 3])
    assert report["const_demo_mse"] == pytest.approx((per_ep * [5, 3]).sum() / 8)
    assert report["const_demo_mse_episode"] == pytest.approx(per_ep.mean())
    assert report["const_demo_mse_lo"] <= report["const_demo_mse"] <= report["const_demo_mse_hi"]
    preds = [np.zeros(5), np.zeros(3)]
    assert demo_mse_report(preds, truth)["demo_mse"] == pytest.approx(demo_mse(preds, truth))
    assert linear_curve(1).tolist() == [0.0] and linear_curve(3).tolist() == [0.0, 0.5, 1.0]
    with pytest.raises(EvaluationError, match=r"episode 1: predicted shape \(2,\)"):
        demo_mse_report([np.zeros(5), np.zeros(2)], truth)


def test_wilson_interval_unchanged():
    lo, hi = stats.wilson_interval(0, 10)
    assert lo == 0.0 and hi == pytest.approx(0.2775, abs=1e-4)
    assert math.isclose(sum(stats.wilson_interval(5, 10)), 1.0)


@pytest.mark.parametrize("df,q", [(1, 12.706205), (2, 4.302653), (4, 2.776445), (10, 2.228139), (30, 2.042272)])
def test_student_t_quantiles_match_the_tables(df, q):
    assert stats.student_t_quantile(0.975, df) == pytest.approx(q, abs=2e-6)
    assert stats.student_t_quantile(0.025, df) == pytest.approx(-q, abs=2e-6)
    assert stats.student_t_cdf(q, df) == pytest.approx(0.975, abs=1e-7)  # q rounded to 6 places
    assert stats.student_t_cdf(0.0, df) == 0.5


def test_mean_interval_over_seeds():
    m, lo, hi = stats.mean_interval([1.0, 2.0, 3.0])  # s = 1, n = 3: half width 4.302653 / sqrt(3)
    assert m == 2.0 and hi - m == pytest.approx(4.302653 / math.sqrt(3), abs=1e-5) and m - lo == pytest.approx(hi - m)
    assert stats.mean_interval([0.5, 0.5, 0.5]) == (0.5, 0.5, 0.5)
    m, lo, hi = stats.mean_interval([0.3])
    assert m == 0.3 and math.isnan(lo) and math.isnan(hi)
    with pytest.raises(ValueError, match="one or more finite values"):
        stats.mean_interval([1.0, float("nan")])
