"""PRIVILEGED reference planner: the trace is the noise-free scripted expert's own path on this very layout.

The expert is run in a render-free shadow copy of the live simulator (state copied at the first frame) until it
has placed the source and retreated; the waypoints are where each of its phases ends (start, above the grasp,
grasp, lifted, over the target, placed, retreated), with its gripper events and heights, projected with the
verifier camera and emitted as the same trace JSON a VLM returns, through the same validation. It measures what a
perfect trace is worth to a verifier (the planner link of the chain), never a default: the flywheel refuses it
for data collection unless `flywheel.allow_privileged` is set.
"""

from __future__ import annotations

import json

import numpy as np

from veritas_core.envs.tabletop.env import TabletopEnv
from veritas_core.envs.tabletop.expert import ScriptedExpert
from veritas_core.planning.planners import TOL_M, OfflinePlanner, PlanningFrame, _reference, register_planner
from veritas_core.planning.repair import validate_trace
from veritas_core.planning.trace import Plan, PlanRejected
from veritas_core.planning.vlm_client import image_sha256

# phase whose end is a waypoint -> (what it is in TOL_M, tolerance factor as the offline planner's, min_hold,
# skippable, gripper event)
PHASE_WAYPOINTS = {
    "approach": ("hover", 1.0, 1, True, None),
    "descend": ("grasp", 0.8, 2, False, "close"),
    "lift": ("lift", 1.2, 1, True, None),
    "transport": ("carry", 1.2, 1, True, None),
    "lower": ("place", 1.0, 1, False, "open"),
    "retreat": ("retreat", 1.5, 1, False, None),
}


def expert_path(env, snapshot=None) -> list[tuple[str, np.ndarray]]:
    """[(phase, TCP position)] of the noise-free expert from the env's current state (or `snapshot`), run in a
    render-free shadow env until it idles or the episode ends."""
    shadow = TabletopEnv(env.task.name, image_size=env.image_size, render=False)
    try:
        shadow.restore(snapshot or env.snapshot())
        obs = shadow.observe()
        expert = ScriptedExpert(shadow.task, noise=0.0)
        path = [("start", obs.ee_pos.copy())]
        while expert.phase != "idle":
            action = expert.act(obs)  # act() may move the expert on to its next phase first
            phase = expert.phase
            result = shadow.step(action)
            obs = result.observation
            path.append((phase, obs.ee_pos.copy()))
            if result.done:
                break
        return path
    finally:
        shadow.close()


class OraclePlanner:
    """The scripted expert's path as a waypoint trace (see the module docstring). Objects and the reference plan
    are the offline planner's (colour detection): only the trace is the oracle's."""

    name = "oracle"
    stand_in = False
    privileged = True

    def __init__(self, tol_fraction: float = 0.06) -> None:
        self.offline = OfflinePlanner(tol_fraction=tol_fraction)
        self.tol_fraction = tol_fraction

    def trace_reply(self, frame: PlanningFrame) -> str:
        if frame.sim is None or frame.camera is None:
            raise PlanRejected("the oracle planner is privileged: it needs the live simulator and the camera")
        path = expert_path(frame.sim)
        ends = [(path[0][1], ("start", 1.5, 1, False, None))]
        for k, (phase, position) in enumerate(path[1:], start=1):
            last_of_phase = k == len(path) - 1 or path[k + 1][0] != phase
            if last_of_phase and phase in PHASE_WAYPOINTS:
                ends.append((position, PHASE_WAYPOINTS[phase]))
        pixels, _ = frame.camera.project(np.array([p for p, _ in ends]))
        tol = self.tol_fraction * max(frame.image_size)
        waypoints = [
            {"uv": [round(float(u), 1), round(float(v), 1)], "tol_px": round(tol * factor, 1), "min_hold": hold,
             "skippable": skip, "weight": 1.0, "gripper": grip, "height_m": round(float(xyz[2]), 3),
             "tol_m": TOL_M[what]}
            for (u, v), (xyz, (what, factor, hold, skip, grip)) in zip(pixels, ends, strict=True)
        ]  # fmt: skip
        notes = "privileged oracle: the noise-free scripted expert's path on this layout"
        return json.dumps({"waypoints": waypoints, "confidence": 1.0, "notes": notes})

    def plan(self, frame: PlanningFrame, reference: bool = True) -> Plan:
        source, target, _ = self.offline._objects(frame)
        trace = validate_trace(self.trace_reply(frame), frame.image_size)
        meta = {"image_hash": image_sha256(frame.rgb), "privileged": True}
        ref = _reference(self.offline.reference_reply, {source.name, target.name}, meta) if reference else None
        return Plan(frame.instruction, (source, target), trace, ref, self.name, False, meta)


register_planner("oracle")(OraclePlanner)
