"""The Verifier interface (the paper's Eq. 3, V(o_t, a_{t:t+H}, l) -> R), the chunk forecast, and the registry.

Per episode: `reset(instruction, first_frame, plan, camera, state)` once; then at every decision `score(context,
chunks)` -> N scores (higher is better) and per-candidate details for the logs; and after every executed control
step `observe(step)`, so verifiers with state (a waypoint index, an FSM stage) advance on what actually happened,
never on a candidate that was not run.

What steering needs to know about a verifier is declared on its class, never probed (`VerifierBase` holds the
defaults):
- `needs_plan`: reset() needs a Plan (a waypoint trace); the planner is only asked for verifiers that need one.
- `needs_reference`: it also needs the plan's object-centric reference waypoints (the constraints verifier).
- `proposes`: it may add candidates of its own (`propose(context, chunks) -> (N + K, H, 7)`) before scoring.
- `privileged`: it reads simulator state (`bind(env)` before reset): a reference that measures headroom in
  simulation, never a default, and refused as a rule that selects training data unless a config asks for it.
- `learned`: it is trained on the episode store first (`fit(store, episode_ids, root, ...) -> model file`), and
  built with `model=<that file>`; the flywheel retrains it every round on the grown store.
- `sim_labels`: a learned verifier whose labels come from the simulator (the privileged lookahead's outcome of
  every candidate, on collection layouts only): it reads no simulator state when it scores, but only a team with a
  simulator of its cell can train it; shown beside its name in every table.
- `trace_complete`: after an episode, whether its plan was followed to the end (None: it keeps no trace).
"""

from __future__ import annotations

import inspect
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from veritas_core.envs.camera import PinholeCamera
from veritas_core.planning.trace import Plan


@dataclass(frozen=True)
class VerifierContext:
    """What a verifier may read at a decision: proprioception, the verifier camera's frame, and how many of the
    chunk's actions will be executed before the next decision (None: all of them)."""

    state: np.ndarray  # (7,) [x, y, z, roll, pitch, yaw, gripper_opening]
    rgb: np.ndarray | None = None
    t: int = 0
    exec_horizon: int | None = None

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
    needs_plan: bool
    needs_reference: bool
    proposes: bool
    privileged: bool
    learned: bool
    sim_labels: bool
    reads_every_frame: bool

    def reset(self, instruction: str, first_frame: np.ndarray | None, plan: Plan | None,
              camera: PinholeCamera | None, state: np.ndarray) -> None: ...  # fmt: skip

    def score(self, context: VerifierContext, chunks: np.ndarray) -> Scores: ...

    def observe(self, step: ExecutedStep) -> None: ...

    @property
    def trace_complete(self) -> bool | None: ...


class VerifierBase:
    """Defaults for the capability flags and the optional members: a verifier that keeps no state between steps
    and needs no plan only writes `score`."""

    name = "verifier"
    needs_plan = False
    needs_reference = False
    proposes = False
    privileged = False
    learned = False
    sim_labels = False
    # reads the camera frame of every executed step in `observe` (a tracker), not only the decisions' frames in
    # `score`: an evaluation that renders only the frames read (evaluate.frames) renders all of them for it
    reads_every_frame = False
    # the verifier section's own fields it takes as parameters (verifier.alpha, verifier.tau), before verifier.params
    config_params: tuple[str, ...] = ()
    # how it scores, declared: part of the code version of the episodes it steers (veritas_core/code_versions.py).
    # Move it when a change alters its scores (tests/test_behaviour_versions.py fingerprints them), never for a
    # refactor: the batches it steered stay cached.
    version = 1

    @classmethod
    def parameter_names(cls) -> tuple[str, ...] | None:
        """The parameters it is built with (the config checks verifier.params against them); None: any."""
        accepted = inspect.signature(cls.__init__).parameters
        if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in accepted.values()):
            return None
        return tuple(name for name in accepted if name != "self")

    @classmethod
    def fit(cls, store, episode_ids: list[str], root, *, camera, k: int, steps: int, seed: int = 0):
        """Train on store episodes and return the model file (learned verifiers only)."""
        raise NotImplementedError(f"verifier {cls.name!r} is not trained on the episode store")

    def reset(self, instruction, first_frame, plan, camera, state) -> None:
        pass

    def score(self, context: VerifierContext, chunks: np.ndarray) -> Scores:
        raise NotImplementedError

    def observe(self, step: ExecutedStep) -> None:
        pass

    def propose(self, context: VerifierContext, chunks: np.ndarray) -> np.ndarray:
        return chunks

    def bind(self, env) -> None:
        """Privileged verifiers receive the live simulator here, before reset."""

    @property
    def trace_complete(self) -> bool | None:
        return None


VERIFIER_REGISTRY: dict[str, Callable[..., Verifier]] = {}


def register_verifier(name: str):
    def decorator(cls):
        if name in VERIFIER_REGISTRY:
            raise ValueError(f"verifier {name!r} is already registered")
        cls.name = name
        VERIFIER_REGISTRY[name] = cls
        return cls

    return decorator


def verifier_class(name: str) -> type:
    """The class registered as `name` (its capability flags, without building it). The registry is full by the
    time this runs: importing this module runs the package's __init__ first, which imports every built-in
    verifier, and each registers itself."""
    if name not in VERIFIER_REGISTRY:
        raise ValueError(f"unknown verifier {name!r}; registered: {', '.join(sorted(VERIFIER_REGISTRY))}")
    return VERIFIER_REGISTRY[name]


def make_verifier(name: str, **params: Any) -> Verifier:
    """The verifier registered as `name`, built with `params` (the config's verifier section)."""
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
    # Written for speed (N = 1024 is a target): the running sum over H runs on an (H, N, 3) copy, in place,
    # measured 1.8x faster than np.clip on the strided slice followed by np.cumsum along H.
    path = np.asarray(chunks, dtype=np.float64)[..., :3].transpose(1, 0, 2).copy()
    np.clip(path, -max_translation, max_translation, out=path)
    path[0] += np.asarray(ee_pos, dtype=np.float64)
    for h in range(1, path.shape[0]):
        path[h] += path[h - 1]
    np.maximum(path, workspace[0], out=path)
    np.minimum(path, workspace[1], out=path)
    return path.transpose(1, 0, 2)


def project(camera: PinholeCamera, points: np.ndarray) -> np.ndarray:
    """(..., 2) pixels of world points with the pinhole model of `camera.project`, without its depth output and
    NaN handling when every point is in front of the camera (the forecast's case); other camera classes keep
    their own `project`."""
    if type(camera).project is not PinholeCamera.project:
        return camera.project(points)[0]
    # component by component: on (N, H) views this measured 1.5x faster than a stacked (..., 3) @ (3, 3) matmul
    a, o = camera.axes, camera.position
    x, y, z = points[..., 0] - o[0], points[..., 1] - o[1], points[..., 2] - o[2]
    depth = -(a[0, 2] * x + a[1, 2] * y + a[2, 2] * z)
    if depth.min(initial=1.0) <= 1e-9:
        return camera.project(points)[0]
    scale = camera.focal_px / depth
    pixels = np.empty((*depth.shape, 2))
    pixels[..., 0] = camera.width / 2 - 0.5 + (a[0, 0] * x + a[1, 0] * y + a[2, 0] * z) * scale
    pixels[..., 1] = camera.height / 2 - 0.5 - (a[0, 1] * x + a[1, 1] * y + a[2, 1] * z) * scale
    return pixels


def forecast_pixels(camera: PinholeCamera, ee_pos: np.ndarray, chunks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """((N, H, 2) projected pixels, (N, H, 3) positions) of each chunk's forecast end-effector path."""
    positions = forecast_positions(ee_pos, chunks)
    return project(camera, positions), positions
