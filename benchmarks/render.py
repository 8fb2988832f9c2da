"""Offscreen MuJoCo frame cost: without shadows (what the suite uses) against with shadows, side by side."""

from __future__ import annotations

import os

from benchmarks.stats import summarize_seconds
from veritas_core.render_probe import render_probe_frames


def run(size: int = 128, frames: int = 50, rounds: int = 3) -> dict:
    """Alternate the two conditions `rounds` times so that machine noise hits both alike."""
    plain: list[float] = []
    shadowed: list[float] = []
    for _ in range(rounds):
        plain += render_probe_frames(size=size, frames=frames, shadows=False)[1][1:]  # first frame warms GL
        shadowed += render_probe_frames(size=size, frames=frames, shadows=True)[1][1:]
    no_shadows, shadows = summarize_seconds(plain), summarize_seconds(shadowed)
    return {
        "benchmark": "render",
        "backend": os.environ.get("MUJOCO_GL"),
        "size": size,
        "no_shadows": no_shadows,
        "shadows": shadows,
        "shadow_cost_ratio": shadows["median_ms"] / no_shadows["median_ms"],
    }
