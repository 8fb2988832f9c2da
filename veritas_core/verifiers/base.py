"""The Verifier interface (the paper's Eq. 3, V(o_t, a_{t:t+H}, l) -> R), the chunk forecast, and the registry.

Per episode: `reset(instruction, first_frame, plan, camera)` once; then at every decision `score(context,
chunks)` -> N scores (higher is better) and per-candidate details for the logs; and after every executed control
step `observe(step)`, so verifiers with state (a waypoint index, an FSM stage) advance on what actually happened,
never on a candidate that was not run.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from veritas_core.envs.camera import PinholeCamera
from veritas_core.planning.trace import Plan


@dataclass(frozen=True)
class VerifierContext:
    """What a verifier may read at a decision: proprioception and the verifier camera's frame."""

    state: np.ndarray  # (7,) [x, y, z, roll, pitch, yaw, gripper_opening]
    rgb: np.ndarray | None = None
    t: int = 0

    @property
    def ee_pos(self) -> np.ndarray:
        return self.state[:3]


@dataclass(frozen=True)
class ExecutedStep:
    """One executed control step: the action and the observation after it."""

    action: np.ndarray  # (7,)
    state: np.ndarray  # (7,) after the step
    rgb: np.ndarray | None = None
    t: int = 0


@dataclass
class Scores:
    scores: np.ndarray  # (N,) higher is better
    details: dict[str, Any] = field(default_factory=dict)  # per-candidate arrays and scalars, JSON-friendly

    @property
    def best(self) -> int:
        return int(np.argmax(self.scores))


class Verifier(Protocol):
    name: str

    def reset(self, instruction: str, first_frame: np.ndarray | None, plan: Plan | None,
              camera: PinholeCamera | None, state: np.ndarray) -> None: ...  # fmt: skip

    def score(self, context: VerifierContext, chunks: np.ndarray) -> Scores: ...

    def observe(self, step: ExecutedStep) -> None: ...


VERIFIER_REGISTRY: dict[str, Callable[..., Verifier]] = {}


def register_verifier(name: str):
    def decorator(cls):
        if name in VERIFIER_REGISTRY:
            raise ValueError(f"verifier {name!r} is already registered")
        cls.name = name
        VERIFIER_REGISTRY[name] = cls
        return cls

    return decorator


def make_verifier(name: str, **params: Any) -> Verifier:
    """The verifier registered as `name`, built with `params` (the config's verifier section)."""
    from veritas_core import verifiers  # noqa: F401 - registers the built-in verifiers

    if name not in VERIFIER_REGISTRY:
        raise ValueError(f"unknown verifier {name!r}; registered: {', '.join(sorted(VERIFIER_REGISTRY))}")
    try:
        return VERIFIER_REGISTRY[name](**params)
    except TypeError as exc:
        raise ValueError(f"verifier {name!r}: {exc}") from None


# --- chunk forecast -----------------------------------------------------------------------------------------------

# The embedded arm's limits (veritas_core.envs.tabletop.env): each step's translation is clipped per axis, then the
# target is bounded to the workspace. Kept here as numbers so verifiers never import the simulator.
MAX_TRANSLATION = 0.05
WORKSPACE = np.array([[0.05, -0.45, 0.0], [0.80, 0.45, 0.35]])


def forecast_positions(ee_pos: np.ndarray, chunks: np.ndarray, max_translation: float = MAX_TRANSLATION,
                       workspace: np.ndarray = WORKSPACE) -> np.ndarray:  # fmt: skip
    """(N, H, 3) end-effector positions after each action of each chunk (N, H, 7), from `ee_pos`, vectorised:
    the deltas clipped as the controller clips them, accumulated, and bounded to the workspace."""
    deltas = np.clip(np.asarray(chunks, dtype=np.float64)[..., :3], -max_translation, max_translation)
    path = np.asarray(ee_pos, dtype=np.float64) + np.cumsum(deltas, axis=1)
    return np.clip(path, workspace[0], workspace[1])


def forecast_pixels(camera: PinholeCamera, ee_pos: np.ndarray, chunks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """((N, H, 2) projected pixels, (N, H, 3) positions) of each chunk's forecast end-effector path."""
    positions = forecast_positions(ee_pos, chunks)
    pixels, _ = camera.project(positions)
    return pixels, positions
