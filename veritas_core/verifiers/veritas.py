"""The VERITAS pixel-trace verifier (Appendix A, Algorithm "VERITAS Verifier"), vectorised over N candidates.

State: the waypoint index i and the hold counter, advanced by `observe` on the executed end-effector pixel:
d_t = ||e_t - W[i].uv||; if d_t < tol_i for >= min_hold frames, i <- i + 1. Score of a candidate: its forecast
pixel path is run through the same rule from the current (i, hold), and at its last step
s = alpha * i / K + (1 - alpha) * exp(-d / tau), with d the distance at that step (before any advance it causes),
and s = 1 once every waypoint is reached. The paper's Section 4.1 form (score = minus the mean distance of the
path to the nearest trace segment) is `form="segment"`.

Options beyond the paper, all off by default (the defaults stay the paper's; each is measured side by side with
it in the verifier comparison). What they answer (measured on the paper form: the trace completes in 96% of
episodes, failures included, and from then on every candidate ties at 1; a candidate one waypoint further along
can score lower; only the first exec_horizon forecast steps are ever executed):
- `skip_ahead`: a skippable waypoint is passed when the path already meets the next waypoint's tolerance.
- `gripper_weight` (beta): traces with gripper events (open / close at a waypoint) penalise candidates whose
  gripper commands contradict the state expected from the events passed so far: s -= beta * mismatch share.
- `depth_aware`: waypoints with an estimated height are lifted to 3D on the calibrated camera's ray; distances are
  measured in 3D and expressed in pixels at the waypoint's depth, so tol_px and tau keep their meaning but motion
  along the viewing ray is no longer free.
- `prefix`: score only the actions that will be executed before the next decision (context.exec_horizon).
- `monotone`: s = (i + exp(-d / tau)) / K: progress dominates distance, so a candidate further along never scores
  lower (the paper's alpha-weighted sum lets proximity outweigh a waypoint).
- `gripper_gate`: a waypoint with a gripper event is only reached with the gripper commanded that way there (the
  grasp waypoint with the jaws closing, the place waypoint with them opening), so passing over the target while
  still carrying no longer completes the trace.
- `hold_check`: between the grasp and the place waypoints, proprioception that says the jaws closed on nothing
  (opening under `empty_opening` while commanded closed, for 2 steps) sends the index back to the grasp waypoint.
- `no_saturation`: once every waypoint is reached the score keeps measuring: closeness to the last waypoint
  (the retreat) times the share of the chunk's gripper commands that agree with the last event (open).
- `tie_break="segment"`: equal scores are ordered by the segment form (closeness of the path to the remaining
  trace) instead of by candidate index.
- `metric_tol`: waypoints with a metric tolerance (`tol_m`) use it, converted to pixels at the waypoint's depth.
The options are one frozen record (`VeritasOptions`); `preset=NAME` picks a named one from PRESETS: "paper" (the
default: every option off), "informative" (prefix, monotone, gripper_gate, hold_check, no_saturation, segment
tie-breaks, metric_tol and depth_aware), and its measured parts "jaw-checks" and "informative-no-jaws". Options
given beside a preset are set on top of it.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
from typing import Literal

import numpy as np

from veritas_core.envs.camera import PinholeCamera
from veritas_core.planning.trace import Plan
from veritas_core.verifiers.base import (
    ExecutedStep,
    Scores,
    VerifierBase,
    VerifierContext,
    forecast_pixels,
    register_verifier,
)


@dataclass(frozen=True)
class VeritasOptions:
    """How the verifier scores beyond alpha and tau (each option is described in this module's docstring). The
    defaults are the paper's form; a preset is a named record of these, and a verifier's own options are set on
    top of its preset, so "veritas:preset=informative,gripper_gate=false" is the informative form less one part."""

    form: Literal["progress", "segment"] = "progress"
    skip_ahead: bool = False
    gripper_weight: float = 0.0
    depth_aware: bool = False
    prefix: bool = False
    monotone: bool = False
    gripper_gate: bool = False
    hold_check: bool = False
    no_saturation: bool = False
    tie_break: Literal["index", "segment"] = "index"
    metric_tol: bool = False
    empty_opening: float = 0.06

    def __post_init__(self) -> None:
        if self.form not in ("progress", "segment"):
            raise ValueError(f"veritas verifier form must be 'progress' or 'segment', got {self.form!r}")
        if self.tie_break not in ("index", "segment"):
            raise ValueError(f"veritas verifier tie_break must be 'index' or 'segment', got {self.tie_break!r}")


_INFORMATIVE = VeritasOptions(prefix=True, monotone=True, gripper_gate=True, hold_check=True, no_saturation=True,
                              tie_break="segment", metric_tol=True, depth_aware=True)  # fmt: skip
# The named forms (`veritas:preset=NAME`). The informative form's parts, as measured side by side on the pixel
# generalist (docs/findings.md): its jaw checks alone, and the rest of it without them.
PRESETS = {
    "paper": VeritasOptions(),
    "informative": _INFORMATIVE,
    "jaw-checks": VeritasOptions(gripper_gate=True, hold_check=True),
    "informative-no-jaws": replace(_INFORMATIVE, gripper_gate=False, hold_check=False),
}
OPTION_NAMES = tuple(f.name for f in fields(VeritasOptions))
EMPTY_STEPS = 2  # executed steps with the jaws closed on nothing before the grasp counts as missed


def segment_distance(points: np.ndarray, polyline: np.ndarray) -> np.ndarray:
    """(...,) distance of each point (..., 2) to the nearest segment of `polyline` (K, 2)."""
    a, b = polyline[:-1], polyline[1:]  # (S, 2)
    ab = b - a
    length2 = np.maximum((ab**2).sum(-1), 1e-12)
    rel = points[..., None, :] - a  # (..., S, 2)
    t = np.clip((rel * ab).sum(-1) / length2, 0.0, 1.0)
    closest = a + t[..., None] * ab
    return np.sqrt(((points[..., None, :] - closest) ** 2).sum(-1)).min(-1)


def break_ties(scores: np.ndarray, secondary: np.ndarray) -> np.ndarray:
    """`scores` with exact ties ordered by `secondary` (in [0, 1]), without reordering anything else: the added
    amount stays below a thousandth of the smallest gap between distinct scores."""
    distinct = np.unique(scores[np.isfinite(scores)])
    gap = float(np.diff(distinct).min()) if len(distinct) > 1 else 1.0
    return scores + 1e-3 * gap * np.clip(secondary, 0.0, 1.0)


@register_verifier("veritas")
class VeritasVerifier(VerifierBase):
    needs_plan = True
    config_params = ("alpha", "tau")

    @classmethod
    def parameter_names(cls) -> tuple[str, ...]:
        return (*OPTION_NAMES, "preset", "alpha", "tau")

    def __init__(self, alpha: float = 0.5, tau: float = 20.0, preset: str | None = "paper", **options) -> None:
        """`preset` names a record of PRESETS (None: the paper's form); `options` are VeritasOptions fields set on
        top of it."""
        if not 0 <= alpha <= 1 or tau <= 0:
            raise ValueError(f"veritas verifier needs 0 <= alpha <= 1 and tau > 0, got alpha={alpha}, tau={tau}")
        preset = "paper" if preset is None else preset
        if preset not in PRESETS:
            raise ValueError(f"veritas verifier preset must be one of {sorted(PRESETS)}, got {preset!r}")
        unknown = sorted(set(options) - set(OPTION_NAMES))
        if unknown:
            raise ValueError(f"veritas verifier: no option {', '.join(unknown)}; options: {', '.join(OPTION_NAMES)}")
        self.alpha, self.tau, self.preset = alpha, tau, preset
        self.options = replace(PRESETS[preset], **options)
        self.index, self.hold, self.empty_steps = 0, 0, 0

    def reset(self, instruction: str, first_frame, plan: Plan | None, camera: PinholeCamera | None,
              state: np.ndarray) -> None:  # fmt: skip
        if plan is None or camera is None:
            raise ValueError("the veritas verifier needs a plan (a waypoint trace) and the verifier camera")
        self.camera, self.plan = camera, plan
        trace = plan.trace
        waypoints = trace.waypoints
        self.uv, self.tol = trace.uv, trace.tol_px
        self.min_hold = np.array([w.min_hold for w in waypoints])
        self.skippable = np.array([w.skippable for w in waypoints])
        self.K = len(waypoints)
        heights = [w.height_m for w in waypoints]
        self.goals_3d = None
        depth = None
        if (self.options.depth_aware or self.options.metric_tol) and all(h is not None for h in heights):
            goals = np.stack([camera.backproject_to_plane(np.array(w.uv), h)
                              for w, h in zip(waypoints, heights, strict=True)])  # fmt: skip
            _, depth = camera.project(goals)
            self.px_per_m = camera.focal_px / np.maximum(depth, 1e-3)  # (K,)
            if self.options.depth_aware:
                self.goals_3d = goals
        if self.options.metric_tol and depth is not None:
            self.tol = np.array([w.tol_m * p if w.tol_m is not None else t
                                 for w, p, t in zip(waypoints, self.px_per_m, self.tol, strict=True)])  # fmt: skip
        self.tol_padded = np.append(self.tol, -1.0)
        self.hold_padded = np.append(self.min_hold, 1 << 30)
        # expected gripper state after passing waypoint k: the last event at or before k (None: no event yet)
        events = [w.gripper for w in waypoints]
        self.has_events = any(e is not None for e in events)
        self.has_event = np.array([e is not None for e in events])
        self.event_open = np.array([1.0 if e == "open" else 0.0 for e in events])
        self.expected_open_after = np.empty(self.K + 1)  # index i -> expected "open" while heading to waypoint i
        state_open = float(state[6] > 0.5)
        self.expected_open_after[0] = state_open
        for k, e in enumerate(events):
            state_open = 1.0 if e == "open" else 0.0 if e == "close" else state_open
            self.expected_open_after[k + 1] = state_open
        self.close_k = next((k for k, e in enumerate(events) if e == "close"), None)
        self.open_k = next((k for k, e in enumerate(events) if e == "open" and k > (self.close_k or -1)), None)
        self.index, self.hold, self.empty_steps = 0, 0, 0

    @property
    def trace_complete(self) -> bool:
        return self.index >= self.K

    @property
    def _plain(self) -> bool:
        """The paper's index rule (no option changes when a waypoint counts as reached): the padded-table path."""
        return not (self.options.skip_ahead or self.options.gripper_gate)

    # -- the index rule, shared by observe (one executed point) and score (N forecast paths) -----------------------

    def _distance(self, pixels: np.ndarray, positions: np.ndarray | None, index: np.ndarray) -> np.ndarray:
        k = np.minimum(index, self.K - 1)
        if self.goals_3d is not None and positions is not None:
            return np.linalg.norm(positions - self.goals_3d[k], axis=-1) * self.px_per_m[k]
        goal = self.uv[k]
        du, dv = pixels[:, 0] - goal[:, 0], pixels[:, 1] - goal[:, 1]
        return np.sqrt(du * du + dv * dv)

    def _advance(self, pixels, positions, index, hold, commanded_open=None):
        """One step of the rule for a batch: returns (d before advancing, new index, new hold). `commanded_open`
        (N,) is the gripper command at this step, for the gripper gate."""
        if self._plain:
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
        if self.options.skip_ahead:
            nxt = np.minimum(index + 1, self.K - 1)
            d_next = self._distance(pixels, positions, index + 1)
            skip = active & self.skippable[k] & (index + 1 < self.K) & (d >= self.tol[k]) & (d_next < self.tol[nxt])
            index = np.where(skip, index + 1, index)
            hold = np.where(skip, 0, hold)
            d = np.where(skip, d_next, d)
            k = np.minimum(index, self.K - 1)
        inside = active & (d < self.tol[k])
        if self.options.gripper_gate and commanded_open is not None:
            inside &= ~self.has_event[k] | (commanded_open == self.event_open[k])
        hold = np.where(inside, hold + 1, 0)
        advance = inside & (hold >= self.min_hold[k])
        return d, np.where(advance, index + 1, index), np.where(advance, 0, hold)

    def observe(self, step: ExecutedStep) -> None:
        pixel, _ = self.camera.project(step.state[:3])
        commanded_open = np.array([float(step.action[6] > 0.5)])
        _, index, hold = self._advance(pixel[None], step.state[None, :3], np.array([self.index]),
                                       np.array([self.hold]), commanded_open)  # fmt: skip
        self.index, self.hold = int(index[0]), int(hold[0])
        if self.options.hold_check and self.close_k is not None:
            carrying = self.close_k < self.index <= (self.open_k if self.open_k is not None else self.K)
            empty = step.state[6] < self.options.empty_opening and step.action[6] < 0.5
            self.empty_steps = self.empty_steps + 1 if carrying and empty else 0
            if self.empty_steps >= EMPTY_STEPS:  # the jaws closed on nothing: the grasp is still to be made
                self.index, self.hold, self.empty_steps = self.close_k, 0, 0

    def score(self, context: VerifierContext, chunks: np.ndarray) -> Scores:
        if self.options.prefix and context.exec_horizon:
            chunks = chunks[:, : context.exec_horizon]
        pixels, positions = forecast_pixels(self.camera, context.ee_pos, chunks)  # (N, H, 2), (N, H, 3)
        n, h = pixels.shape[:2]
        if self.options.form == "segment":
            d = self._segment_distance(pixels)  # (N, H)
            scores = -d.mean(axis=1)
            return Scores(scores, {"mean_segment_distance_px": d.mean(axis=1), "index": self.index,
                                   "forecast_px_end": pixels[:, -1]})  # fmt: skip
        index = np.full(n, self.index)
        hold = np.full(n, self.hold)
        mismatch = np.zeros(n)
        d = np.zeros(n)
        fast = self._plain and self.goals_3d is None and not (self.options.gripper_weight and self.has_events)
        if fast:  # the paper's rule in pixels, on per-step contiguous columns (the N = 1024 hot path)
            us, vs = np.ascontiguousarray(pixels[..., 0].T), np.ascontiguousarray(pixels[..., 1].T)
            goal_u, goal_v = np.append(self.uv[:, 0], self.uv[-1, 0]), np.append(self.uv[:, 1], self.uv[-1, 1])
        commanded = (chunks[:, :, 6] > 0.5).astype(float)  # (N, H) gripper commanded open
        for step in range(h):
            if fast:
                du, dv = us[step] - goal_u[index], vs[step] - goal_v[index]
                d = np.sqrt(du * du + dv * dv)
                hold = (hold + 1) * (d < self.tol_padded[index])
                advance = hold >= self.hold_padded[index]
                index, hold = index + advance, hold * ~advance
                continue
            d, index, hold = self._advance(pixels[:, step], positions[:, step], index, hold, commanded[:, step])
            if self.options.gripper_weight and self.has_events:
                expected_open = self.expected_open_after[np.minimum(index, self.K)]
                # Near a pending event waypoint (within twice its tolerance) either command is fine: the event
                # is due there, and the index only advances after min_hold frames inside the tolerance.
                k = np.minimum(index, self.K - 1)
                due = (index < self.K) & self.has_event[k] & (d < 2 * self.tol[k])
                mismatch += np.where(due, 0.0, np.abs(commanded[:, step] - expected_open)) / h
        done = index >= self.K
        if self.options.no_saturation or self.options.monotone:
            # distance at the last step to the waypoint in play (the last one once all are reached)
            d = self._distance(pixels[:, -1], positions[:, -1], index)
        proximity = np.exp(-d / self.tau)
        if self.options.no_saturation and self.has_events:
            agree = 1.0 - np.abs(commanded - self.expected_open_after[self.K]).mean(axis=1)
            proximity = np.where(done, proximity * agree, proximity)
        progress = index / self.K
        if self.options.monotone:
            scores = (np.minimum(index, self.K) + proximity) / self.K
            if not self.options.no_saturation:
                scores = np.where(done, 1.0 + 1.0 / self.K, scores)
        else:
            scores = self.alpha * progress + (1 - self.alpha) * proximity
            if not self.options.no_saturation:
                scores = np.where(done, 1.0, scores)
        if self.options.gripper_weight and self.has_events:
            scores = scores - self.options.gripper_weight * mismatch
        if self.options.tie_break == "segment":
            scores = break_ties(scores, np.exp(-self._segment_distance(pixels).mean(axis=1) / self.tau))
        details = {"index_end": index, "progress": progress, "distance_px": d, "gripper_mismatch": mismatch,
                   "index": self.index, "forecast_px_end": pixels[:, -1]}  # fmt: skip
        return Scores(scores, details)

    def _segment_distance(self, pixels: np.ndarray) -> np.ndarray:
        remaining = self.uv[min(self.index, self.K - 1) :] if self.index < self.K - 1 else self.uv[-2:]
        return segment_distance(pixels, remaining)
