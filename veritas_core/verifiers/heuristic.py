"""The heuristic verifier (Appendix A, Algorithms "Stage FSM Update" and "Heuristic Verifier").

A stage machine APPROACH -> ALIGN -> ENGAGE -> MANIPULATE -> RELEASE -> SETTLE -> DONE, driven by smoothed
geometric features from the tracked source and target and the end-effector pixel: end-effector to source distance
and source to target distance (both normalised by object scale), whether the source moves with the end effector,
and the gripper state. `fsm_update` is Algorithm 3 line by line. The score of a state is
(stage rank + progress within the stage) / 6, 1 at DONE. A candidate is scored by running the machine forward
over its forecast path (the source assumed to move with the gripper while grasped and the gripper closed).
Stall detection: no score gain over `stall_steps` executed steps; an optional `diagnose(instruction, frames)`
hook (a VLM call, in the paper) is invoked once per stall and its answer kept in the details.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from veritas_core.envs.camera import PinholeCamera
from veritas_core.perception.detector import PerFrameTracker, Tracker
from veritas_core.planning.trace import Plan
from veritas_core.verifiers.base import (
    ExecutedStep,
    Scores,
    VerifierBase,
    VerifierContext,
    forecast_pixels,
    register_verifier,
)

STAGES = ("APPROACH", "ALIGN", "ENGAGE", "MANIPULATE", "RELEASE", "SETTLE", "DONE")
RANK = {s: i for i, s in enumerate(STAGES)}


def fsm_update(s: str, engaged: bool, released: bool, progress_good: bool, is_grasped: bool, task_done: bool) -> str:
    """Algorithm 3 (Stage FSM Update), verbatim in structure."""
    if s == "APPROACH":
        if engaged or is_grasped:
            s = "ALIGN"
    elif s == "ALIGN":
        if is_grasped and progress_good:
            s = "MANIPULATE"
        elif engaged and progress_good:
            s = "ENGAGE"
        elif not engaged:
            s = "APPROACH"
    elif s == "ENGAGE":
        if progress_good:
            s = "MANIPULATE"
        elif not engaged and not is_grasped:
            s = "ALIGN"
    elif s == "MANIPULATE":
        if released:
            s = "RELEASE"
    elif s == "RELEASE":
        if progress_good:
            s = "SETTLE"
        elif not released:
            s = "MANIPULATE"
    else:
        if s == "SETTLE" and task_done:
            s = "DONE"
    return s


@dataclass(frozen=True)
class HeuristicState:
    stage: str
    ee: np.ndarray  # end-effector pixel
    source: np.ndarray  # source pixel
    d_es: float  # smoothed ee-source distance / source scale
    d_st: float  # smoothed source-target distance / target scale
    was_grasped: bool
    progress_history: tuple[float, ...]


@register_verifier("heuristic")
class HeuristicVerifier(VerifierBase):
    needs_plan = True  # the plan's objects: which to track as source and target
    reads_every_frame = True  # its tracker follows the objects frame by frame

    def __init__(
        self,
        engage_tol: float = 1.5,
        grasp_tol: float = 1.2,
        done_tol: float = 0.8,
        smoothing: float = 0.5,
        progress_window: int = 3,
        min_gain: float = 0.02,
        stall_steps: int = 10,
        diagnose: Callable[[str, list], str] | None = None,
        tracker: Tracker | None = None,
    ) -> None:
        self.engage_tol, self.grasp_tol, self.done_tol = engage_tol, grasp_tol, done_tol
        self.smoothing, self.progress_window, self.min_gain = smoothing, progress_window, min_gain
        self.stall_steps, self.diagnose = stall_steps, diagnose
        self.tracker = tracker or PerFrameTracker()

    def reset(self, instruction: str, first_frame, plan: Plan | None, camera: PinholeCamera | None,
              state: np.ndarray) -> None:  # fmt: skip
        if plan is None or camera is None or first_frame is None:
            raise ValueError("the heuristic verifier needs the plan's objects, the first frame and the camera")
        self.instruction, self.plan, self.camera = instruction, plan, camera
        self.source_name, self.target_name = plan.object("source").name, plan.object("target").name
        tracked = self.tracker.reset(first_frame, (self.source_name, self.target_name))
        src, tgt = tracked[self.source_name], tracked[self.target_name]
        self.source_scale, self.target_scale = src.scale_px, tgt.scale_px
        self.target = np.array(tgt.center, dtype=float)
        ee, _ = camera.project(state[:3])
        source = np.array(src.center, dtype=float)
        d_es = float(np.linalg.norm(ee - source)) / self.source_scale
        d_st = float(np.linalg.norm(source - self.target)) / self.target_scale
        self.d_es0, self.d_st0 = max(d_es, 1e-6), max(d_st, 1e-6)
        self.state = HeuristicState("APPROACH", ee, source, d_es, d_st, False, (0.0,))
        self.frames: deque = deque(maxlen=6)
        self.best_score, self.since_gain, self.diagnoses = 0.0, 0, []

    # -- features, progress and the step of the machine, for one (possibly hypothetical) frame ------------------

    def _progress(self, stage: str, d_es: float, d_st: float) -> float:
        if RANK[stage] <= RANK["ENGAGE"]:
            return float(np.clip(1 - d_es / self.d_es0, 0, 1))
        if stage == "MANIPULATE":
            return float(np.clip(1 - d_st / self.d_st0, 0, 1))
        return 1.0

    def _step(self, st: HeuristicState, ee: np.ndarray, source: np.ndarray, closed: bool) -> HeuristicState:
        k = self.smoothing
        d_es = k * st.d_es + (1 - k) * float(np.linalg.norm(ee - source)) / self.source_scale
        d_st = k * st.d_st + (1 - k) * float(np.linalg.norm(source - self.target)) / self.target_scale
        ee_motion, src_motion = ee - st.ee, source - st.source
        co_moving = np.linalg.norm(src_motion) > 0.5 and np.linalg.norm(src_motion - ee_motion) < 0.5 * max(
            np.linalg.norm(ee_motion), 1.0
        )
        is_grasped = bool(closed and d_es < self.grasp_tol and (co_moving or st.was_grasped))
        engaged = bool(d_es < self.engage_tol)
        released = bool(not closed and st.was_grasped)
        task_done = bool(d_st < self.done_tol and not closed and np.linalg.norm(src_motion) < 1.0)
        p_now = self._progress(st.stage, d_es, d_st)
        history = (*st.progress_history, p_now)[-(self.progress_window + 1) :]
        progress_good = bool(history[-1] - history[0] >= self.min_gain or p_now >= 0.9)
        stage = fsm_update(st.stage, engaged, released, progress_good, is_grasped, task_done)
        if stage != st.stage:
            history = (self._progress(stage, d_es, d_st),)
        return HeuristicState(stage, ee, source, d_es, d_st, st.was_grasped or is_grasped, history)

    def _value(self, st: HeuristicState) -> float:
        if st.stage == "DONE":
            return 1.0
        return (RANK[st.stage] + self._progress(st.stage, st.d_es, st.d_st)) / (len(STAGES) - 1)

    def observe(self, step: ExecutedStep) -> None:
        ee, _ = self.camera.project(step.state[:3])
        source = self.state.source
        if step.rgb is not None:
            tracked = self.tracker.update(step.rgb)
            if tracked[self.source_name].visible:
                source = np.array(tracked[self.source_name].center, dtype=float)
            if tracked[self.target_name].visible:
                self.target = np.array(tracked[self.target_name].center, dtype=float)
            self.frames.append(step.rgb)
        self.state = self._step(self.state, ee, source, closed=step.state[6] < 0.5)
        value = self._value(self.state)
        if value > self.best_score + 1e-6:
            self.best_score, self.since_gain = value, 0
        else:
            self.since_gain += 1
        if self.since_gain == self.stall_steps and self.diagnose is not None:
            self.diagnoses.append(self.diagnose(self.instruction, list(self.frames)))

    @property
    def trace_complete(self) -> bool:
        return self.state.stage == "DONE"

    @property
    def stalled(self) -> bool:
        return self.since_gain >= self.stall_steps

    def score(self, context: VerifierContext, chunks: np.ndarray) -> Scores:
        pixels, _ = forecast_pixels(self.camera, context.ee_pos, chunks)
        scores, stages = np.zeros(len(chunks)), []
        for i in range(len(chunks)):
            st = self.state
            for h in range(pixels.shape[1]):
                closed = bool(chunks[i, h, 6] < 0.5)
                carried = st.was_grasped and closed and RANK[st.stage] >= RANK["ALIGN"]
                source = st.source + (pixels[i, h] - st.ee) if carried else st.source
                st = self._step(st, pixels[i, h], source, closed)
            scores[i] = self._value(st)
            stages.append(st.stage)
        return Scores(scores, {"stage_end": stages, "stage": self.state.stage, "stalled": self.stalled,
                               "diagnoses": list(self.diagnoses)})  # fmt: skip
