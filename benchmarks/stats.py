"""Summary statistics for benchmark timings: medians and quartiles, never means of a noisy shared box."""

from __future__ import annotations

import statistics


def summarize_seconds(samples: list[float]) -> dict[str, float]:
    """Median and interquartile range in milliseconds over repeated measurements."""
    if not samples:
        raise ValueError("no timing samples")
    ordered = sorted(samples)
    q1, _, q3 = statistics.quantiles(ordered, n=4) if len(ordered) >= 2 else (ordered[0],) * 3
    return {
        "median_ms": statistics.median(ordered) * 1e3,
        "q1_ms": q1 * 1e3,
        "q3_ms": q3 * 1e3,
        "n": len(ordered),
    }
