"""The Env protocol: what the steering loop needs from a robot or a simulator, and nothing more.

Action layout (Bridge / WidowX): [dx, dy, dz, droll, dpitch, dyaw, gripper]: end-effector translation in metres and
rotation in radians per control step, in the world frame, and an absolute gripper command in [0, 1], 1 = open.
State layout: [x, y, z, roll, pitch, yaw, gripper_opening] of the tool centre point (opening in [0, 1]).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

# the robot's layout, recorded as is
from veritas_core.dataset_format import ACTION_DIM, ACTION_NAMES, STATE_DIM, STATE_NAMES  # noqa: F401
from veritas_core.envs.camera import PinholeCamera


class InvalidActionError(ValueError):
    """An action that must never reach the robot: wrong shape, NaN or infinite values."""


class EpisodeOverError(RuntimeError):
    """step() after the episode ended."""


@dataclass(frozen=True)
class Observation:
    t: int  # control steps since reset
    state: np.ndarray  # (STATE_DIM,) proprioception, see STATE_NAMES
    # Privileged: name -> (7,) position xyz + quaternion wxyz. For scripted experts and metrics only; a policy or
    # verifier that reads it would be cheating.
    object_poses: dict[str, np.ndarray]
    rgb: np.ndarray | None = None  # (H, W, 3) uint8 from the fixed third-person camera
    depth: np.ndarray | None = None  # (H, W) float32 metres along the optical axis

    @property
    def ee_pos(self) -> np.ndarray:
        return self.state[:3]

    @property
    def ee_rpy(self) -> np.ndarray:
        return self.state[3:6]

    @property
    def gripper_opening(self) -> float:
        return float(self.state[6])


@dataclass(frozen=True)
class StepResult:
    observation: Observation
    terminated: bool  # ended early: physics instability or an object lost; always a failure
    truncated: bool  # reached the task's step limit
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def done(self) -> bool:
        return self.terminated or self.truncated


@runtime_checkable
class Env(Protocol):
    """A manipulation environment. A real robot implements the same five members."""

    instruction: str
    max_steps: int
    camera: PinholeCamera

    def reset(self, *, layout: int | None = None, seed: int | None = None) -> Observation:
        """Start an episode from fixed configuration `layout` or from a random layout drawn with `seed`."""
        ...

    def step(self, action: np.ndarray) -> StepResult:
        """Apply one (ACTION_DIM,) action for one control period."""
        ...

    def close(self) -> None: ...


def validate_action(action: Any) -> np.ndarray:
    """Reject what must never reach the robot, before any physics: returns a float64 copy."""
    try:
        array = np.asarray(action, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InvalidActionError(f"action is not numeric: {exc}") from None
    if array.shape != (ACTION_DIM,):
        raise InvalidActionError(f"action must have shape ({ACTION_DIM},) {ACTION_NAMES}, got {array.shape}")
    bad = ~np.isfinite(array)
    if bad.any():
        names = [ACTION_NAMES[i] for i in np.flatnonzero(bad)]
        raise InvalidActionError(f"action has non-finite values in {names}: {array.tolist()}")
    return array.copy()
