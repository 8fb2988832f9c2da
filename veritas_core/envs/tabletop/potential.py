"""PRIVILEGED. A stage potential of the task from simulator state, and a lookahead that runs candidate chunks in a
shadow copy of the scene and scores where each one leaves it.

These are references that measure headroom (what a perfect short-horizon judge of the N candidates could gain),
never defaults and never a rule that selects training data unless a config asks for it explicitly. A deployable
verifier sees camera frames and proprioception only; this module reads object poses and contacts.

The potential orders the stages of a pick-and-place, each later stage worth more than anything before it:
    failed (physics, object lost)                -1
    reach the grasp point (position, jaw yaw)     0 .. 1.5
    grasped by both pads: lifted, carried, lowered 2 .. 5
    released over the target                      5.5 .. 5.75
    success (SimplerEnv's rule holds now)         6 .. 6.75
It does not saturate at success: among candidates that keep the task solved it prefers the one that leaves the
jaws open and clear above the source and the source centred on the target, so a chunk that is about to knock a
placed carrot off the plate loses to one that retreats. Moving a distractor costs up to 0.5, within the stage's
band (a stage is never worth less than the one before it).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from veritas_core.envs.base import InvalidActionError
from veritas_core.envs.tabletop.env import TabletopEnv, wrap_angle
from veritas_core.envs.tabletop.expert import YAW_SYMMETRY, grasp_pose
from veritas_core.envs.tabletop.scene import OBJECTS
from veritas_core.envs.tabletop.success import MOVED

# the potential's bands: failed < 0 <= reach < 2 <= grasped < 5.5 <= released < 6 <= success (the audit and the
# privileged lookahead read a candidate's stage from them)
STAGE_EDGES = (0.0, 2.0, 5.5, 6.0)


def stage_of(potentials: np.ndarray) -> np.ndarray:
    """0 failed, 1 reach, 2 grasped, 3 released over the target, 4 success."""
    return np.searchsorted(np.asarray(STAGE_EDGES), np.asarray(potentials, dtype=float), side="right")


REACH_SCALE_M = 0.10  # reaching earns exp(-distance / this): some credit for getting closer from anywhere
LIFT_M = 0.03  # the source's bottom this far above its rest height counts as lifted
CARRY_RANGE_M = 0.30  # source-to-target distance over which carrying earns its share
LOWER_RANGE_M = 0.08
CLEAR_M = 0.05  # jaws this far above the source's top count as retreated
OPEN = 0.6  # gripper opening above which the jaws count as open
STAGES = ("failed", "reach", "grasped", "released", "success")
BAND_FLOOR = {"reach": 0.0, "grasped": 2.0, "released": 5.5, "success": 6.0}
WRONG_OBJECT = 0.5


@dataclass(frozen=True)
class Potential:
    value: float
    stage: str


def stage_potential(env: TabletopEnv, terminated: bool = False) -> Potential:
    """The potential of the env's current state (see the module docstring)."""
    if terminated:
        return Potential(-1.0, "failed")
    d, task = env.data, env.task
    m = env.success.measure()
    source_body, source = env.model.body(task.source).id, OBJECTS[task.source]
    src_pos, src_quat = d.xpos[source_body], d.xquat[source_body]
    state = env.observe_state()
    tcp, yaw, opening = state[:3], state[5], state[6]
    wrong = any(v > MOVED for v in m["moves"].values())
    src_top = src_pos[2] - source.rest_z + 2 * source.half_height
    clear = float(np.clip((tcp[2] - src_top) / CLEAR_M, 0.0, 1.0)) * float(opening > OPEN)
    if m["success"]:
        centred = 1.0 - min(m["xy_distance"] / (OBJECTS[task.target].half_diagonal_xy + 1e-3), 1.0)
        return _within_band(6.0 + 0.5 * clear + 0.25 * centred, "success", wrong)
    if not m["grasped"] and m["xy_ok"] and -0.01 <= m["z_gap"] <= task.z_tolerance + 0.03:
        return _within_band(5.5 + 0.25 * clear, "released", wrong)
    if m["grasped"]:
        height = src_pos[2] - source.rest_z
        lift = 1.0 if m["xy_ok"] else float(np.clip(height / LIFT_M, 0.0, 1.0))
        carry = 1.5 * (1.0 - min(m["xy_distance"] / CARRY_RANGE_M, 1.0))
        lower = 0.5 * float(m["xy_ok"]) * (1.0 - min(abs(m["z_gap"]) / LOWER_RANGE_M, 1.0))
        return _within_band(2.0 + lift + carry + lower, "grasped", wrong)
    grasp, grasp_yaw = grasp_pose(task.source, np.concatenate([src_pos, src_quat]))
    closeness = float(np.exp(-np.linalg.norm(tcp - grasp) / REACH_SCALE_M))
    symmetry = YAW_SYMMETRY.get(task.source, np.pi)
    align = 0.5 * (1.0 + np.cos(wrap_angle(yaw - grasp_yaw) * 2 * np.pi / symmetry))
    return _within_band(1.5 * closeness * (0.7 + 0.3 * align), "reach", wrong)


def _within_band(value: float, stage: str, wrong: bool) -> Potential:
    """The stage's value, less the cost of a moved distractor, never below the stage's floor."""
    return Potential(max(value - WRONG_OBJECT * wrong, BAND_FLOOR[stage]), stage)


class Lookahead:
    """Runs each candidate's first `horizon` actions in a render-free shadow env restored to the live env's
    state, and returns the potential each one reaches. One shadow per live env, built on first use."""

    def __init__(self, env: TabletopEnv) -> None:
        if not isinstance(env, TabletopEnv):
            raise TypeError(f"the privileged lookahead needs the embedded MuJoCo env, got {type(env).__name__}")
        self.env = env
        self.shadow: TabletopEnv | None = None

    def potentials(self, chunks: np.ndarray, horizon: int) -> tuple[np.ndarray, list[str]]:
        """((N,) potentials, N stage names) after `horizon` actions of each chunk (fewer if the episode ends)."""
        if self.shadow is None:
            self.shadow = TabletopEnv(self.env.task.name, image_size=self.env.image_size, render=False)
        snapshot = self.env.snapshot()
        values, stages = np.empty(len(chunks)), []
        for i, chunk in enumerate(np.asarray(chunks)):
            self.shadow.restore(snapshot)
            terminated = False
            try:
                for action in chunk[:horizon]:
                    result = self.shadow.step(action)
                    terminated = result.terminated
                    if result.done:
                        break
            except InvalidActionError:  # a non-finite candidate is never executed: it reaches nothing
                values[i] = -np.inf
                stages.append("failed")
                continue
            p = stage_potential(self.shadow, terminated)
            values[i] = p.value
            stages.append(p.stage)
        return values, stages

    def close(self) -> None:
        if self.shadow is not None:
            self.shadow.close()
