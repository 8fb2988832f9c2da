"""Scripted experts: pick the source and place it on (or in) the target, from privileged object poses.

The expert is closed-loop over phases (approach, descend, close, lift, transport, lower, release, retreat, idle),
each a goal for the tool centre point that it moves toward at a bounded speed. `noise` is the stand-in for the
variability of human teleoperation (the demo-noise knob of pretraining): action noise, a random approach
via-point, grasp and placement offsets, yaw error and speed changes, all scaled by one number (0 = clean).
`style` is what differs between operators rather than between one operator's attempts (the pretraining corpus
draws one per demonstration): the side and height of the approach, where along the object the jaws close, which
of a cube's face pairs they take, the carry height, and an occasional re-grasp. The default style is the single
strategy the SimplerEnv tasks' demonstrations have always used.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from veritas_core.envs.base import Observation
from veritas_core.envs.tabletop.env import TCP_BOUNDS, wrap_angle
from veritas_core.envs.tabletop.scene import OBJECTS
from veritas_core.envs.tabletop.tasks import TaskSpec

HOVER_Z = 0.10
CARRY_Z = 0.12
CARRY_Z_BASKET = 0.15  # clears the basket walls with the eggplant hanging below the jaws
CLOSE_STEPS = 3
RELEASE_STEPS = 2
POSITION_TOLERANCE = 0.006
YAW_TOLERANCE = 0.06

# Where each object is grasped, in its body frame (the spoon by its handle, the others at their centre) and how
# the jaws must be turned: a yaw symmetry of pi for elongated objects, pi/2 for cubes.
GRASP_OFFSET = {"spoon": (-0.025, 0.0), "carrot": (-0.008, 0.0)}
YAW_SYMMETRY = {"green_cube": np.pi / 2, "yellow_cube": np.pi / 2}


def yaw_of(quat_wxyz: np.ndarray) -> float:
    w, x, y, z = quat_wxyz
    return float(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))


def nearest_equivalent_yaw(target: float, current: float, symmetry: float) -> float:
    """The yaw equal to `target` modulo `symmetry` that is closest to `current`."""
    return current + ((target - current + symmetry / 2) % symmetry - symmetry / 2)


def grasp_pose(source: str, pose: np.ndarray, offset=(0.0, 0.0), yaw_error: float = 0.0) -> tuple[np.ndarray, float]:
    """(TCP position, jaw yaw) of the expert's grasp of `source` at `pose` (xyz + quaternion wxyz): the spoon
    by its handle, the others near their centre; `offset` and `yaw_error` are the noise draws."""
    yaw = yaw_of(pose[3:])
    local = np.array(GRASP_OFFSET.get(source, (0.0, 0.0))) + np.asarray(offset)
    c, s = np.cos(yaw), np.sin(yaw)
    xy = pose[:2] + np.array([c * local[0] - s * local[1], s * local[0] + c * local[1]])
    grasp_z = max(pose[2] - 0.004, TCP_BOUNDS[0, 2])
    symmetry = YAW_SYMMETRY.get(source, np.pi)
    return np.array([xy[0], xy[1], grasp_z]), nearest_equivalent_yaw(yaw + yaw_error, 0.0, symmetry)


# Where along its long axis an operator may grasp each object, metres from the default grasp point (the spoon on
# its handle only: -6 to +1.5 cm is the capsule, the default -2.5 cm).
GRASP_ALONG = {"spoon": (-0.02, 0.012), "carrot": (-0.025, 0.02), "eggplant": (-0.025, 0.025)}
REGRASP_LIFT = 0.03


@dataclass(frozen=True)
class ExpertStyle:
    """One operator's strategy for one episode. The defaults are the suite's original single strategy."""

    hover_z: float = HOVER_Z
    carry_z: float | None = None  # None: CARRY_Z (CARRY_Z_BASKET into the basket)
    approach_offset: tuple[float, float] = (0.0, 0.0)  # via-point at hover height, xy from above the grasp
    grasp_along: float = 0.0  # metres along the object's long axis from the default grasp point
    yaw_turn: int = 0  # cubes: take the face pair a quarter turn away (+1 or -1) instead of the nearest
    regrasp: bool = False  # open after the first close, lift, descend and close again

    @classmethod
    def draw(cls, rng: np.random.Generator, source: str, target: str) -> ExpertStyle:
        side = rng.uniform(-np.pi, np.pi)
        reach = rng.uniform(0.0, 0.08)
        low, high = GRASP_ALONG.get(source, (0.0, 0.0))
        carry = rng.uniform(0.14, 0.17) if target == "basket" else rng.uniform(0.09, 0.15)
        turn = int(rng.choice([-1, 1])) if source in YAW_SYMMETRY and rng.random() < 0.3 else 0
        return cls(
            hover_z=float(rng.uniform(0.07, 0.12)), carry_z=float(carry),
            approach_offset=(float(reach * np.cos(side)), float(reach * np.sin(side))),
            grasp_along=float(rng.uniform(low, high)), yaw_turn=turn, regrasp=bool(rng.random() < 0.15),
        )  # fmt: skip


@dataclass
class ExpertNoise:
    """Per-episode draws of the variability knobs, all zero when scale = 0."""

    action_sigma: float
    yaw_sigma: float
    via_offset: np.ndarray
    grasp_offset: np.ndarray
    grasp_yaw: float
    place_offset: np.ndarray
    speed: float

    @classmethod
    def draw(cls, rng: np.random.Generator, scale: float) -> ExpertNoise:
        if scale < 0:
            raise ValueError(f"expert noise scale must be >= 0, got {scale}")
        return cls(
            action_sigma=0.003 * scale,
            yaw_sigma=0.02 * scale,
            via_offset=np.concatenate([rng.uniform(-0.04, 0.04, 2), rng.uniform(0.0, 0.04, 1)]) * scale,
            grasp_offset=np.array([rng.uniform(-0.012, 0.012), rng.uniform(-0.003, 0.003)]) * scale,
            grasp_yaw=float(rng.uniform(-0.12, 0.12) * scale),
            place_offset=rng.uniform(-0.025, 0.025, 2) * scale,
            speed=float(np.clip(1.0 + rng.uniform(-0.3, 0.15) * scale, 0.5, 1.3)),
        )


class ScriptedExpert:
    """One episode's expert. Call `act(observation)` every control step."""

    def __init__(self, task: TaskSpec, *, noise: float = 0.0, seed: int = 0, style: ExpertStyle | None = None) -> None:
        self.task = task
        self.rng = np.random.default_rng(seed)
        self.noise = ExpertNoise.draw(self.rng, noise)
        self.style = style or ExpertStyle()
        self.phase = "approach"
        self.phase_steps = 0
        self.via_reached = noise == 0 and self.style.approach_offset == (0.0, 0.0)
        self._regrasped = False
        self._grasp_yaw: float | None = None
        self._hold_offset = 0.0  # source centre height above the TCP once grasped

    def _grasp_pose(self, obs: Observation) -> tuple[np.ndarray, float]:
        offset = self.noise.grasp_offset + np.array([self.style.grasp_along, 0.0])
        position, yaw = grasp_pose(self.task.source, obs.object_poses[self.task.source], offset,
                                   self.noise.grasp_yaw)  # fmt: skip
        return position, yaw + self.style.yaw_turn * YAW_SYMMETRY.get(self.task.source, np.pi)

    def _place_point(self, obs: Observation) -> np.ndarray:
        target = obs.object_poses[self.task.target]
        surface_z = target[2] + self.task.support_z
        source = OBJECTS[self.task.source]
        clearance = 0.02 if self.task.target == "basket" else 0.012
        z = surface_z + source.rest_z - self._hold_offset + clearance
        return np.array([target[0] + self.noise.place_offset[0], target[1] + self.noise.place_offset[1], z])

    def _goal(self, obs: Observation) -> tuple[np.ndarray, float | None, float]:
        """(TCP goal, yaw goal or None to hold yaw, gripper command) for the current phase."""
        carry_z = self.style.carry_z or (CARRY_Z_BASKET if self.task.target == "basket" else CARRY_Z)
        if self.phase in ("approach", "descend"):
            grasp, yaw = self._grasp_pose(obs)
            self._grasp_yaw = yaw
            if self.phase == "descend":
                return grasp, yaw, 1.0
            hover = np.array([grasp[0], grasp[1], self.style.hover_z])
            if not self.via_reached:
                via = hover + self.noise.via_offset
                via[:2] += self.style.approach_offset
                return via, yaw, 1.0
            return hover, yaw, 1.0
        if self.phase == "close":
            return obs.ee_pos.copy(), None, 0.0
        if self.phase == "regrasp_open":
            return obs.ee_pos.copy(), None, 1.0
        if self.phase == "regrasp_lift":
            grasp, yaw = self._grasp_pose(obs)
            return np.array([grasp[0], grasp[1], grasp[2] + REGRASP_LIFT]), yaw, 1.0
        if self.phase == "lift":
            return np.array([obs.ee_pos[0], obs.ee_pos[1], carry_z]), None, 0.0
        place = self._place_point(obs)
        if self.phase == "transport":
            return np.array([place[0], place[1], carry_z]), None, 0.0
        if self.phase == "lower":
            return place, None, 0.0
        if self.phase == "release":
            return obs.ee_pos.copy(), None, 1.0
        return np.array([obs.ee_pos[0], obs.ee_pos[1], carry_z]), None, 1.0  # retreat and idle

    def _advance(self, obs: Observation, goal: np.ndarray, yaw_goal: float | None) -> None:
        reached = np.linalg.norm(goal - obs.ee_pos) < POSITION_TOLERANCE and (
            yaw_goal is None or abs(wrap_angle(yaw_goal - obs.ee_rpy[2])) < YAW_TOLERANCE
        )
        self.phase_steps += 1
        if self.phase == "approach" and reached and not self.via_reached:
            self.via_reached = True
            return
        timed = {"close": CLOSE_STEPS, "release": RELEASE_STEPS, "regrasp_open": RELEASE_STEPS}
        done = self.phase_steps >= timed[self.phase] if self.phase in timed else reached
        if not done:
            return
        if self.phase == "close" and self.style.regrasp and not self._regrasped:
            self._regrasped = True  # an operator unhappy with the first grasp: open, back off, try again
            self.phase, self.phase_steps = "regrasp_open", 0
            return
        if self.phase == "regrasp_open":
            self.phase, self.phase_steps = "regrasp_lift", 0
            return
        if self.phase == "regrasp_lift":
            self.phase, self.phase_steps = "descend", 0
            return
        if self.phase == "close":
            source = obs.object_poses[self.task.source]
            self._hold_offset = float(source[2] - obs.ee_pos[2])
        order = ["approach", "descend", "close", "lift", "transport", "lower", "release", "retreat", "idle"]
        if self.phase != "idle":
            self.phase = order[order.index(self.phase) + 1]
            self.phase_steps = 0

    def act(self, obs: Observation) -> np.ndarray:
        goal, yaw_goal, gripper = self._goal(obs)
        self._advance(obs, goal, yaw_goal)
        goal, yaw_goal, gripper = self._goal(obs)  # the phase may have just changed
        speed = {"descend": 0.02, "lower": 0.02, "lift": 0.025, "regrasp_lift": 0.02}.get(self.phase, 0.035)
        speed *= self.noise.speed
        delta = goal - obs.ee_pos
        distance = np.linalg.norm(delta)
        if distance > speed:
            delta *= speed / distance
        dyaw = 0.0 if yaw_goal is None else float(np.clip(wrap_angle(yaw_goal - obs.ee_rpy[2]), -0.2, 0.2))
        # Hold roll and pitch level: the jaws must stay vertical for a top-down grasp.
        droll, dpitch = -obs.ee_rpy[0], -obs.ee_rpy[1]
        action = np.array([*delta, droll, dpitch, dyaw, gripper])
        action[:3] += self.rng.normal(0.0, self.noise.action_sigma, 3)
        action[5] += self.rng.normal(0.0, self.noise.yaw_sigma)
        return action
