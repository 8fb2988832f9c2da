"""The VERITAS pixel-trace verifier (Appendix A, Algorithm "VERITAS Verifier"), vectorised over N candidates.

State: the waypoint index i and the hold counter, advanced by `observe` on the executed end-effector pixel:
d_t = ||e_t - W[i].uv||; if d_t < tol_i for >= min_hold frames, i <- i + 1. Score of a candidate: its forecast
pixel path is run through the same rule from the current (i, hold), and at its last step
s = alpha * i / K + (1 - alpha) * exp(-d / tau), with d the distance at that step (before any advance it causes),
and s = 1 once every waypoint is reached. The paper's Section 4.1 form (score = minus the mean distance of the
path to the nearest trace segment) is `form="segment"`.

Options beyond the paper, all off by default (the defaults stay the paper's until measurements say otherwise):
- `skip_ahead`: a skippable waypoint is passed when the path already meets the next waypoint's tolerance.
- `gripper_weight` (beta): traces with gripper events (open / close at a waypoint) penalise candidates whose
  gripper commands contradict the state expected from the events passed so far: s -= beta * mismatch share.
- `depth_aware`: waypoints with an estimated height are lifted to 3D on the calibrated camera's ray; distances are
  measured in 3D and expressed in pixels at the waypoint's depth, so tol_px and tau keep their meaning but motion
  along the viewing ray is no longer free.
"""

from __future__ import annotations

from typing import Literal

import numpy as np

from veritas_core.envs.camera import PinholeCamera
from veritas_core.planning.trace import Plan
from veritas_core.verifiers.base import ExecutedStep, Scores, VerifierContext, forecast_pixels, register_verifier


def segment_distance(points: np.ndarray, polyline: np.ndarray) -> np.ndarray:
    """(...,) distance of each point (..., 2) to the nearest segment of `polyline` (K, 2)."""
    a, b = polyline[:-1], polyline[1:]  # (S, 2)
    ab = b - a
    length2 = np.maximum((ab**2).sum(-1), 1e-12)
    rel = points[..., None, :] - a  # (..., S, 2)
    t = np.clip((rel * ab).sum(-1) / length2, 0.0, 1.0)
    closest = a + t[..., None] * ab
    return np.sqrt(((points[..., None, :] - closest) ** 2).sum(-1)).min(-1)


@register_verifier("veritas")
class VeritasVerifier:
    def __init__(self, alpha: float = 0.5, tau: float = 20.0, form: Literal["progress", "segment"] = "progress",
                 skip_ahead: bool = False, gripper_weight: float = 0.0, depth_aware: bool = False) -> None:  # fmt: skip
        if not 0 <= alpha <= 1 or tau <= 0:
            raise ValueError(f"veritas verifier needs 0 <= alpha <= 1 and tau > 0, got alpha={alpha}, tau={tau}")
        if form not in ("progress", "segment"):
            raise ValueError(f"veritas verifier form must be 'progress' or 'segment', got {form!r}")
        self.alpha, self.tau, self.form = alpha, tau, form
        self.skip_ahead, self.gripper_weight, self.depth_aware = skip_ahead, gripper_weight, depth_aware
        self.index, self.hold = 0, 0

    def reset(self, instruction: str, first_frame, plan: Plan | None, camera: PinholeCamera | None,
              state: np.ndarray) -> None:  # fmt: skip
        if plan is None or camera is None:
            raise ValueError("the veritas verifier needs a plan (a waypoint trace) and the verifier camera")
        self.camera, self.plan = camera, plan
        trace = plan.trace
        self.uv, self.tol = trace.uv, trace.tol_px
        self.min_hold = np.array([w.min_hold for w in trace.waypoints])
        self.skippable = np.array([w.skippable for w in trace.waypoints])
        self.K = len(trace.waypoints)
        self.tol_padded = np.append(self.tol, -1.0)
        self.hold_padded = np.append(self.min_hold, 1 << 30)
        # expected gripper state after passing waypoint k: the last event at or before k (None: no event yet)
        events = [w.gripper for w in trace.waypoints]
        self.has_events = any(e is not None for e in events)
        self.has_event = np.array([e is not None for e in events])
        self.expected_open_after = np.empty(self.K + 1)  # index i -> expected "open" while heading to waypoint i
        state_open = float(state[6] > 0.5)
        self.expected_open_after[0] = state_open
        for k, e in enumerate(events):
            state_open = 1.0 if e == "open" else 0.0 if e == "close" else state_open
            self.expected_open_after[k + 1] = state_open
        heights = [w.height_m for w in trace.waypoints]
        self.goals_3d = None
        if self.depth_aware and all(h is not None for h in heights):
            self.goals_3d = np.stack([camera.backproject_to_plane(np.array(w.uv), h)
                                      for w, h in zip(trace.waypoints, heights, strict=True)])  # fmt: skip
            _, depth = camera.project(self.goals_3d)
            self.px_per_m = camera.focal_px / np.maximum(depth, 1e-3)  # (K,)
        self.index, self.hold = 0, 0

    # -- the index rule, shared by observe (one executed point) and score (N forecast paths) -----------------------

    def _distance(self, pixels: np.ndarray, positions: np.ndarray | None, index: np.ndarray) -> np.ndarray:
        k = np.minimum(index, self.K - 1)
        if self.goals_3d is not None and positions is not None:
            return np.linalg.norm(positions - self.goals_3d[k], axis=-1) * self.px_per_m[k]
        goal = self.uv[k]
        du, dv = pixels[:, 0] - goal[:, 0], pixels[:, 1] - goal[:, 1]
        return np.sqrt(du * du + dv * dv)

    def _advance(self, pixels, positions, index, hold):
        """One step of the rule for a batch: returns (d before advancing, new index, new hold)."""
        if not self.skip_ahead:
            # The paper's rule, with per-waypoint tables padded by one "done" entry (tolerance -1: never inside)
            # so no index clamping is needed: the hot path at N = 1024.
            d = self._distance(pixels, positions, index)
            inside = d < self.tol_padded[index]
            hold = (hold + 1) * inside
            advance = hold >= self.hold_padded[index]
            return d, index + advance, hold * ~advance
        active = index < self.K
        d = self._distance(pixels, positions, index)
        k = np.minimum(index, self.K - 1)
        if self.skip_ahead:
            nxt = np.minimum(index + 1, self.K - 1)
            d_next = self._distance(pixels, positions, index + 1)
            skip = active & self.skippable[k] & (index + 1 < self.K) & (d >= self.tol[k]) & (d_next < self.tol[nxt])
            index = np.where(skip, index + 1, index)
            hold = np.where(skip, 0, hold)
            d = np.where(skip, d_next, d)
            k = np.minimum(index, self.K - 1)
        inside = active & (d < self.tol[k])
        hold = np.where(inside, hold + 1, 0)
        advance = inside & (hold >= self.min_hold[k])
        return d, np.where(advance, index + 1, index), np.where(advance, 0, hold)

    def observe(self, step: ExecutedStep) -> None:
        pixel, _ = self.camera.project(step.state[:3])
        _, index, hold = self._advance(pixel[None], step.state[None, :3], np.array([self.index]),
                                       np.array([self.hold]))  # fmt: skip
        self.index, self.hold = int(index[0]), int(hold[0])

    def score(self, context: VerifierContext, chunks: np.ndarray) -> Scores:
        pixels, positions = forecast_pixels(self.camera, context.ee_pos, chunks)  # (N, H, 2), (N, H, 3)
        n, h = pixels.shape[:2]
        if self.form == "segment":
            remaining = self.uv[min(self.index, self.K - 1) :] if self.index < self.K - 1 else self.uv[-2:]
            d = segment_distance(pixels, remaining)  # (N, H)
            scores = -d.mean(axis=1)
            return Scores(scores, {"mean_segment_distance_px": d.mean(axis=1), "index": self.index,
                                   "forecast_px_end": pixels[:, -1]})  # fmt: skip
        index = np.full(n, self.index)
        hold = np.full(n, self.hold)
        mismatch = np.zeros(n)
        d = np.zeros(n)
        fast = not self.skip_ahead and self.goals_3d is None
        if fast:  # the paper's rule in pixels, on per-step contiguous columns (the N = 1024 hot path)
            us, vs = np.ascontiguousarray(pixels[..., 0].T), np.ascontiguousarray(pixels[..., 1].T)
            goal_u, goal_v = np.append(self.uv[:, 0], self.uv[-1, 0]), np.append(self.uv[:, 1], self.uv[-1, 1])
        for step in range(h):
            if fast:
                du, dv = us[step] - goal_u[index], vs[step] - goal_v[index]
                d = np.sqrt(du * du + dv * dv)
                hold = (hold + 1) * (d < self.tol_padded[index])
                advance = hold >= self.hold_padded[index]
                index, hold = index + advance, hold * ~advance
            else:
                d, index, hold = self._advance(pixels[:, step], positions[:, step], index, hold)
            if self.gripper_weight and self.has_events:
                expected_open = self.expected_open_after[np.minimum(index, self.K)]
                commanded_open = (chunks[:, step, 6] > 0.5).astype(float)
                # Near a pending event waypoint (within twice its tolerance) either command is fine: the event
                # is due there, and the index only advances after min_hold frames inside the tolerance.
                k = np.minimum(index, self.K - 1)
                due = (index < self.K) & self.has_event[k] & (d < 2 * self.tol[k])
                mismatch += np.where(due, 0.0, np.abs(commanded_open - expected_open)) / h
        progress = index / self.K
        scores = self.alpha * progress + (1 - self.alpha) * np.exp(-d / self.tau)
        scores = np.where(index >= self.K, 1.0, scores)
        if self.gripper_weight and self.has_events:
            scores = scores - self.gripper_weight * mismatch
        details = {"index_end": index, "progress": progress, "distance_px": d, "gripper_mismatch": mismatch,
                   "index": self.index, "forecast_px_end": pixels[:, -1]}  # fmt: skip
        return Scores(scores, details)
