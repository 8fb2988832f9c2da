"""The VLM-constraints verifier (Appendix A, Algorithm "VLM-Constraints Verifier"), vectorised over N.

The plan's waypoints are references (role:source, role:target, object:<name>, midpoint(a,b)); every frame the
tracker re-detects the plan's objects and each reference resolves to a pixel goal g_i with a scale (the object's
half box diagonal; a midpoint takes the mean of its parts). d = ||e - g_i|| / scale(g_i) against tol_norm, with
hysteresis (once inside, the end effector stays inside until d > tol (1 + hysteresis)) and min_hold. When the
index has not moved for `stall_steps` executed steps and the pending waypoint W[i] is skippable, it is skipped
(the Algorithm's "stalled and next waypoint skippable": W[i] is the next waypoint to reach). Scores:
s = alpha i / K + (1 - alpha) exp(-d / tau_norm), 1 once all are reached, from each candidate's forecast path
with the goals held at their current resolution.
"""

from __future__ import annotations

import re

import numpy as np

from veritas_core.envs.camera import PinholeCamera
from veritas_core.perception.detector import ObjectDetection, PerFrameTracker, Tracker
from veritas_core.planning.trace import Plan
from veritas_core.verifiers.base import (
    ExecutedStep,
    Scores,
    VerifierBase,
    VerifierContext,
    forecast_pixels,
    register_verifier,
)

_MIDPOINT = re.compile(r"^midpoint\((.*)\)$")


def _split(inner: str) -> tuple[str, str]:
    depth = 0
    for i, ch in enumerate(inner):
        depth += ch == "("
        depth -= ch == ")"
        if ch == "," and depth == 0:
            return inner[:i], inner[i + 1 :]
    raise ValueError(f"midpoint needs two references: {inner!r}")


def resolve_reference(ref: str, plan: Plan, tracked: dict[str, ObjectDetection]) -> tuple[np.ndarray, float]:
    """(pixel goal (2,), scale px) of a reference given the current tracked objects."""
    ref = ref.strip()
    m = _MIDPOINT.match(ref)
    if m:
        a, b = _split(m.group(1))
        (ga, sa), (gb, sb) = resolve_reference(a, plan, tracked), resolve_reference(b, plan, tracked)
        return (ga + gb) / 2, (sa + sb) / 2
    if ref.startswith("role:"):
        obj = plan.object(ref[len("role:") :])
    elif ref.startswith("object:"):
        obj = plan.object(ref[len("object:") :])
    else:
        raise ValueError(f"unknown reference {ref!r}")
    if obj is None:
        raise ValueError(f"reference {ref!r} names no object of the plan")
    d = tracked.get(obj.name)
    if d is None or not np.isfinite(d.center).all():
        return np.array(obj.center, dtype=float), obj.scale_px  # never seen by the tracker: the plan's detection
    return np.array(d.center, dtype=float), d.scale_px


@register_verifier("vlm_constraints")
class ConstraintsVerifier(VerifierBase):
    needs_plan = True
    reads_every_frame = True  # its tracker follows the objects frame by frame
    config_params = ("alpha", "tau")
    needs_reference = True

    def __init__(self, alpha: float = 0.5, tau: float = 1.0, hysteresis: float = 0.2, stall_steps: int = 8,
                 tracker: Tracker | None = None) -> None:  # fmt: skip
        if not 0 <= alpha <= 1 or tau <= 0 or hysteresis < 0 or stall_steps < 1:
            raise ValueError("vlm_constraints needs 0 <= alpha <= 1, tau > 0, hysteresis >= 0, stall_steps >= 1")
        self.alpha, self.tau, self.hysteresis, self.stall_steps = alpha, tau, hysteresis, stall_steps
        self.tracker = tracker or PerFrameTracker()

    def reset(self, instruction: str, first_frame, plan: Plan | None, camera: PinholeCamera | None,
              state: np.ndarray) -> None:  # fmt: skip
        if plan is None or plan.reference is None or camera is None or first_frame is None:
            raise ValueError("vlm_constraints needs a reference plan, the first frame and the verifier camera")
        self.plan, self.camera = plan, camera
        self.waypoints = plan.reference.waypoints
        self.K = len(self.waypoints)
        self.tracked = self.tracker.reset(first_frame, tuple(o.name for o in plan.objects))
        self.index, self.hold, self.inside, self.since_advance = 0, 0, False, 0

    def _goal(self, index: int) -> tuple[np.ndarray, float]:
        return resolve_reference(self.waypoints[min(index, self.K - 1)].ref, self.plan, self.tracked)

    def _goals(self) -> tuple[np.ndarray, np.ndarray]:
        resolved = [self._goal(k) for k in range(self.K)]
        return np.stack([g for g, _ in resolved]), np.array([s for _, s in resolved])

    def _advance(self, pixels, goals, scales, index, hold, inside):
        k = np.minimum(index, self.K - 1)
        active = index < self.K
        d = np.linalg.norm(pixels - goals[k], axis=-1) / scales[k]
        tol = np.array([w.tol_norm for w in self.waypoints])[k]
        hold_req = np.array([w.min_hold for w in self.waypoints])[k]
        inside = active & np.where(inside, d < tol * (1 + self.hysteresis), d < tol)
        hold = np.where(inside, hold + 1, 0)
        advance = inside & (hold >= hold_req)
        return d, np.where(advance, index + 1, index), np.where(advance, 0, hold), inside & ~advance

    def observe(self, step: ExecutedStep) -> None:
        if step.rgb is not None:
            self.tracked = self.tracker.update(step.rgb)
        goals, scales = self._goals()
        pixel, _ = self.camera.project(step.state[:3])
        _, index, hold, inside = self._advance(pixel[None], goals, scales, np.array([self.index]),
                                               np.array([self.hold]), np.array([self.inside]))  # fmt: skip
        advanced = int(index[0]) > self.index
        self.index, self.hold, self.inside = int(index[0]), int(hold[0]), bool(inside[0])
        self.since_advance = 0 if advanced else self.since_advance + 1
        if (self.since_advance >= self.stall_steps and self.index < self.K - 1
                and self.waypoints[self.index].skippable):  # fmt: skip
            self.index, self.hold, self.inside, self.since_advance = self.index + 1, 0, False, 0

    @property
    def trace_complete(self) -> bool:
        return self.index >= self.K

    def score(self, context: VerifierContext, chunks: np.ndarray) -> Scores:
        goals, scales = self._goals()
        pixels, _ = forecast_pixels(self.camera, context.ee_pos, chunks)
        n = pixels.shape[0]
        index, hold, inside = np.full(n, self.index), np.full(n, self.hold), np.full(n, self.inside)
        d = np.zeros(n)
        for step in range(pixels.shape[1]):
            d, index, hold, inside = self._advance(pixels[:, step], goals, scales, index, hold, inside)
        progress = index / self.K
        scores = np.where(index >= self.K, 1.0, self.alpha * progress + (1 - self.alpha) * np.exp(-d / self.tau))
        return Scores(scores, {"index_end": index, "progress": progress, "distance_norm": d, "index": self.index})
