"""Binomial confidence intervals for success rates."""

from __future__ import annotations

import math


def _binom_cdf(k: int, n: int, p: float) -> float:
    """P(X <= k) for X ~ Binomial(n, p), summed in log space so that n in the thousands stays exact enough."""
    if k < 0:
        return 0.0
    if k >= n:
        return 1.0
    if p <= 0.0:
        return 1.0
    if p >= 1.0:
        return 0.0
    log_p, log_q = math.log(p), math.log1p(-p)
    terms = [math.lgamma(n + 1) - math.lgamma(i + 1) - math.lgamma(n - i + 1) + i * log_p + (n - i) * log_q
             for i in range(k + 1)]  # fmt: skip
    top = max(terms)
    return min(1.0, math.exp(top) * sum(math.exp(t - top) for t in terms))


def _bisect(f, lo: float = 0.0, hi: float = 1.0, iterations: int = 60) -> float:
    """Root of a function that is decreasing on [lo, hi]."""
    for _ in range(iterations):
        mid = (lo + hi) / 2
        if f(mid) > 0:
            lo = mid
        else:
            hi = mid
    return (lo + hi) / 2


def clopper_pearson(successes: int, trials: int, confidence: float = 0.95) -> tuple[float, float]:
    """Exact (Clopper-Pearson) interval for a binomial proportion: conservative, valid at any n."""
    if trials <= 0 or not 0 <= successes <= trials:
        raise ValueError(f"need 0 <= successes <= trials and trials > 0, got {successes}/{trials}")
    alpha = 1 - confidence
    lower = 0.0 if successes == 0 else _bisect(lambda p: alpha / 2 - (1 - _binom_cdf(successes - 1, trials, p)))
    upper = 1.0 if successes == trials else _bisect(lambda p: _binom_cdf(successes, trials, p) - alpha / 2)
    return lower, upper


def rate_with_interval(successes: int, trials: int) -> dict[str, float | int]:
    low, high = clopper_pearson(successes, trials)
    return {"successes": successes, "trials": trials, "rate": successes / trials, "ci95_low": low, "ci95_high": high}


def paired_difference(pairs: list[tuple[bool, bool]], resamples: int = 4000, seed: int = 0) -> dict[str, float]:
    """Mean of (b - a) over paired outcomes (same layout, same sampling seed) with a 95% percentile bootstrap
    interval over the pairs."""
    import numpy as np

    if not pairs:
        raise ValueError("no pairs")
    diff = np.array([float(b) - float(a) for a, b in pairs])
    rng = np.random.default_rng(seed)
    means = diff[rng.integers(0, len(diff), (resamples, len(diff)))].mean(axis=1)
    low, high = np.percentile(means, [2.5, 97.5])
    return {"mean": float(diff.mean()), "ci95_low": float(low), "ci95_high": float(high), "pairs": len(diff)}


def auroc(scores: list[float], labels: list[bool], resamples: int = 2000, seed: int = 0) -> dict[str, float] | None:
    """Area under the ROC curve of `scores` predicting `labels` (the Mann-Whitney probability that a random
    positive outscores a random negative, ties counted half), with a 95% percentile bootstrap interval over
    episodes. None when one class is missing (no AUROC exists)."""
    import numpy as np

    s, y = np.asarray(scores, dtype=float), np.asarray(labels, dtype=bool)
    if y.all() or not y.any():
        return None

    def area(s: np.ndarray, y: np.ndarray) -> float:
        pos, neg = s[y], s[~y]
        greater = (pos[:, None] > neg[None, :]).sum() + 0.5 * (pos[:, None] == neg[None, :]).sum()
        return float(greater / (len(pos) * len(neg)))

    rng = np.random.default_rng(seed)
    draws = []
    for _ in range(resamples):
        idx = rng.integers(0, len(s), len(s))
        if y[idx].any() and not y[idx].all():
            draws.append(area(s[idx], y[idx]))
    low, high = np.percentile(draws, [2.5, 97.5])
    return {"auroc": area(s, y), "ci95_low": float(low), "ci95_high": float(high), "episodes": len(s),
            "successes": int(y.sum())}  # fmt: skip


def paired_efficiency(triples: list[tuple[bool, bool, bool]], resamples: int = 4000, seed: int = 0) -> dict | None:
    """(verifier - base) / (oracle - base) over triples of outcomes of the same episode spec (layout, sampling
    seed) under the plain policy, a verifier and the privileged oracle, with a 95% percentile bootstrap interval
    over the triples; resamples where the oracle gains nothing are left out. None when it never gains."""
    import numpy as np

    if not triples:
        return None
    t = np.array(triples, dtype=float)  # (M, 3): base, verifier, oracle

    def ratio(rows: np.ndarray) -> float | None:
        gain = rows[:, 2].mean() - rows[:, 0].mean()
        return None if gain <= 1e-9 else float((rows[:, 1].mean() - rows[:, 0].mean()) / gain)

    value = ratio(t)
    if value is None:
        return None
    rng = np.random.default_rng(seed)
    draws = [r for r in (ratio(t[rng.integers(0, len(t), len(t))]) for _ in range(resamples)) if r is not None]
    if not draws:
        return {"efficiency": value, "ci95_low": None, "ci95_high": None, "triples": len(t)}
    low, high = np.percentile(draws, [2.5, 97.5])
    return {"efficiency": value, "ci95_low": float(low), "ci95_high": float(high), "triples": len(t)}
