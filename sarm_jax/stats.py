"""Interval estimates and paired tests shared by the reward-model and policy evaluations."""

from __future__ import annotations

import math
from fractions import Fraction


def wilson_interval(successes: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (95% by default).

    Unlike the normal approximation it stays inside [0, 1] and is informative at 0 or n
    successes, which is where policy success rates of small evaluation sets often sit.
    """
    successes, n = int(successes), int(n)
    if n < 1:
        raise ValueError(f"wilson_interval needs n >= 1 trials, got {n}")
    if not 0 <= successes <= n:
        raise ValueError(f"wilson_interval: successes must be in [0, {n}], got {successes}")
    p = successes / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def _check_level(level: float, n_resamples: int, where: str) -> None:
    if not 0.0 < float(level) < 1.0:
        raise ValueError(f"{where}: level must be in (0, 1), got {level}")
    if int(n_resamples) < 1:
        raise ValueError(f"{where}: n_resamples must be >= 1, got {n_resamples}")


def _percentiles(draws, level: float) -> tuple[float, float]:
    import numpy as np

    a = (1.0 - float(level)) / 2.0
    lo, hi = np.quantile(np.asarray(draws, np.float64), [a, 1.0 - a])
    return float(lo), float(hi)


def stratified_bootstrap(statistic, strata, n_resamples: int = 2000, seed: int = 0,
                         level: float = 0.95) -> tuple[float, float]:
    """Percentile bootstrap interval of `statistic(indices)` over items resampled with
    replacement *within* each stratum, so every resample keeps each stratum's count.

    `strata` holds one label per item; `statistic` receives an int array of item indices (one
    resample, stratum by stratum) and returns a float, recomputing from scratch anything
    derived from the sample (for rollouts: the PSE/FE threshold xi).  Deterministic given
    `seed`.
    """
    import numpy as np

    _check_level(level, n_resamples, "stratified_bootstrap")
    strata = np.asarray(strata)
    if strata.ndim != 1 or strata.size == 0:
        raise ValueError(f"stratified_bootstrap: strata must be a non-empty 1-D sequence, got shape {strata.shape}")
    groups = [np.nonzero(strata == s)[0] for s in sorted(set(strata.tolist()), key=str)]
    rng = np.random.default_rng(seed)
    draws = np.empty(int(n_resamples), np.float64)
    for r in range(int(n_resamples)):
        idx = np.concatenate([g[rng.integers(0, g.size, g.size)] for g in groups])
        draws[r] = float(statistic(idx))
    return _percentiles(draws, level)


def bootstrap_mean_interval(values, weights=None, n_resamples: int = 2000, seed: int = 0,
                            level: float = 0.95) -> tuple[float, float]:
    """Percentile bootstrap interval of a (weighted) mean `sum(w v) / sum(w)`, resampling items.

    With per-episode MSEs as `values` and frame counts as `weights` this is the per-frame Demo
    MSE resampled by episode (frames of one episode are not independent); without weights it
    is the per-episode mean.  Deterministic given `seed`.
    """
    import numpy as np

    _check_level(level, n_resamples, "bootstrap_mean_interval")
    v = np.asarray(values, np.float64).reshape(-1)
    if v.size == 0:
        raise ValueError("bootstrap_mean_interval: need at least one value")
    if not np.isfinite(v).all():
        raise ValueError("bootstrap_mean_interval: values must be finite")
    w = np.ones_like(v) if weights is None else np.asarray(weights, np.float64).reshape(-1)
    if w.shape != v.shape or (w < 0).any() or w.sum() <= 0:
        raise ValueError(f"bootstrap_mean_interval: weights must be {v.size} non-negative numbers with a positive sum")
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, v.size, (int(n_resamples), v.size))
    ws = w[idx]
    with np.errstate(invalid="ignore", divide="ignore"):
        draws = (ws * v[idx]).sum(1) / ws.sum(1)
    draws = draws[np.isfinite(draws)]  # a resample of only zero-weight items has no mean
    return _percentiles(draws, level)


def mcnemar_exact(correct_a, correct_b) -> dict[str, float]:
    """McNemar's exact test on paired per-item correctness of two models (same items, same order).

    b = items A gets right and B wrong, c = the reverse; under H0 (equal accuracy) b ~
    Binomial(b + c, 1/2).  Returns {"b", "c", "p"} with the two-sided p = min(1, 2 P(X <=
    min(b, c))), and p = 1 when the models never disagree.
    """
    import numpy as np

    a = np.asarray(correct_a)
    bb = np.asarray(correct_b)
    if a.shape != bb.shape or a.ndim != 1:
        raise ValueError(f"mcnemar_exact: need two equally long 1-D sequences, got shapes {a.shape} and {bb.shape}")
    if not (np.isin(a, (0, 1)).all() and np.isin(bb, (0, 1)).all()):
        raise ValueError("mcnemar_exact: correctness values must be booleans (or 0/1)")
    a, bb = a.astype(bool), bb.astype(bool)
    b = int(np.sum(a & ~bb))
    c = int(np.sum(~a & bb))
    n = b + c
    if n == 0:
        return {"b": 0, "c": 0, "p": 1.0}
    k = min(b, c)
    # exact integer arithmetic: 2**n overflows a float beyond about a thousand disagreements
    tail = Fraction(sum(math.comb(n, i) for i in range(k + 1)), 2**n)
    return {"b": b, "c": c, "p": float(min(Fraction(1), 2 * tail))}


def _betainc(a: float, b: float, x: float) -> float:
    """The regularised incomplete beta function I_x(a, b) by its continued fraction (Lentz)."""
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    if x > (a + 1.0) / (a + b + 2.0):  # the fraction converges fast only below the mean
        return 1.0 - _betainc(b, a, 1.0 - x)
    front = math.exp(math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b) + a * math.log(x) + b * math.log1p(-x)) / a
    tiny = 1e-300
    f, c, d = 1.0, 1.0, 0.0
    for i in range(400):
        m = i // 2
        if i == 0:
            num = 1.0
        elif i % 2 == 0:
            num = m * (b - m) * x / ((a + 2 * m - 1) * (a + 2 * m))
        else:
            num = -(a + m) * (a + b + m) * x / ((a + 2 * m) * (a + 2 * m + 1))
        d = 1.0 + num * d
        d = 1.0 / (d if abs(d) > tiny else tiny)
        c = 1.0 + num / c
        c = c if abs(c) > tiny else tiny
        f *= c * d
        if abs(1.0 - c * d) < 1e-14:
            break
    return front * (f - 1.0)


def student_t_cdf(t: float, df: float) -> float:
    """P(T <= t) for Student's t with `df` degrees of freedom."""
    if df <= 0:
        raise ValueError(f"student_t_cdf: df must be > 0, got {df}")
    tail = 0.5 * _betainc(df / 2.0, 0.5, df / (df + t * t))
    return 1.0 - tail if t > 0 else tail


def student_t_quantile(p: float, df: float) -> float:
    """The `p` quantile of Student's t (bisection on `student_t_cdf`, to 1e-10)."""
    if not 0.0 < p < 1.0:
        raise ValueError(f"student_t_quantile: p must be in (0, 1), got {p}")
    if p < 0.5:
        return -student_t_quantile(1.0 - p, df)
    lo, hi = 0.0, 1.0
    while student_t_cdf(hi, df) < p:
        hi *= 2.0
    while hi - lo > 1e-10 * max(1.0, hi):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if student_t_cdf(mid, df) < p else (lo, mid)
    return 0.5 * (lo + hi)


def mean_interval(values, level: float = 0.95) -> tuple[float, float, float]:
    """(mean, lo, hi): the Student-t interval of the mean of a few independent runs (training
    seeds), `mean +- t_{(1+level)/2, n-1} s / sqrt(n)`; lo = hi = nan for a single run."""
    import numpy as np

    v = np.asarray(values, np.float64).reshape(-1)
    if v.size == 0 or not np.isfinite(v).all():
        raise ValueError(f"mean_interval: need one or more finite values, got {v.tolist()}")
    if not 0.0 < float(level) < 1.0:
        raise ValueError(f"mean_interval: level must be in (0, 1), got {level}")
    m = float(v.mean())
    if v.size == 1:
        return m, float("nan"), float("nan")
    half = student_t_quantile((1.0 + level) / 2.0, v.size - 1) * float(v.std(ddof=1)) / math.sqrt(v.size)
    return m, m - half, m + half
