"""What a recorded episode is, for the LeRobot datasets this project writes: the feature names, the control rate,
the training-only label files beside a dataset, and `Demo`, one episode's arrays. Shared by generators/ (the
scripted demonstrations) and data/ (the episode store's exports and the one LeRobot writer), below both, so
that neither reaches into the other for them."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

FPS = 5  # the suite's control rate
# the robot's layout, as the env gives it and every dataset records it
STATE_NAMES = ("x", "y", "z", "roll", "pitch", "yaw", "gripper_opening")
ACTION_NAMES = ("dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper")
STATE_DIM = len(STATE_NAMES)
ACTION_DIM = len(ACTION_NAMES)
OBS_STATE = "observation.state"
OBS_ENV_STATE = "observation.environment_state"
ACTION = "action"
# Which scene slots each instruction's demonstrated task moved and placed onto (the operator's task label, as
# Bridge annotates every episode with its instruction), as {instruction: [source slot, target slot]} beside the
# dataset's own metadata: training-only supervision for the generalist's slot attention, never an input (see
# flow_policy's grounding_loss_weight). Written only with the scene encoder.
GROUNDING_FILE = "veritas_grounding.json"
# The pixel policy's counterpart, per frame: where the detector sees the instruction's source and target in the
# camera frame, (visible, u, v) each with u, v in [-1, 1], as a (frames, 6) array in the dataset's frame order
# (LeRobot's `index`) beside its metadata. Training-only supervision of the keypoint encoder, as the slot labels
# are of the scene policy's attention; never an input. A file, not a dataset feature: LeRobot's processors drop a
# batch key that is not an observation, and an observation key would become a policy input.
GROUNDING_PX_FILE = "veritas_grounding_px.npy"
IDLE_TAIL = 3


@dataclass(frozen=True)
class PolicyLayout:
    """How a LeRobot policy trained elsewhere reads and drives the suite (generator.features): the camera frame
    resized to `image_size` (None: as rendered), the state components it reads, in its order, and its action
    components, in its order (all of them: the robot takes every one). The same map turns the suite's frames,
    states and actions into the policy's at inference and when D_auto is exported for its fine-tune, so the
    policy trains on what it reads. The identity map changes nothing and keys nothing."""

    image_size: int | None = None
    state: tuple[str, ...] = STATE_NAMES
    action: tuple[str, ...] = ACTION_NAMES

    def __post_init__(self) -> None:
        unknown = [n for n in self.state if n not in STATE_NAMES] + [n for n in self.action if n not in ACTION_NAMES]
        if unknown:
            raise ValueError(f"unknown state or action components {unknown}: the state is {', '.join(STATE_NAMES)}; "
                             f"the action {', '.join(ACTION_NAMES)}")  # fmt: skip
        if sorted(self.action) != sorted(ACTION_NAMES):
            raise ValueError(f"the action must name each of {', '.join(ACTION_NAMES)} once, in the policy's order "
                             f"(got {', '.join(self.action)}): the robot takes every component")  # fmt: skip
        if not self.state or len(set(self.state)) != len(self.state):
            raise ValueError(f"the state must name at least one component, each once (got {list(self.state)})")

    @property
    def identity(self) -> bool:
        return self.image_size is None and self.state == STATE_NAMES and self.action == ACTION_NAMES

    def to_dict(self) -> dict:
        return {"image_size": self.image_size, "state": list(self.state), "action": list(self.action)}

    @classmethod
    def from_dict(cls, payload: dict | None) -> PolicyLayout:
        payload = payload or {}
        return cls(payload.get("image_size"), tuple(payload.get("state", STATE_NAMES)),
                   tuple(payload.get("action", ACTION_NAMES)))  # fmt: skip

    def policy_state(self, state: np.ndarray) -> np.ndarray:
        """(..., 7) suite states -> (..., len(state)) in the policy's order."""
        return np.asarray(state)[..., [STATE_NAMES.index(n) for n in self.state]]

    def policy_action(self, action: np.ndarray) -> np.ndarray:
        """(..., 7) suite actions -> the policy's order (what its dataset records)."""
        return np.asarray(action)[..., [ACTION_NAMES.index(n) for n in self.action]]

    def suite_action(self, action: np.ndarray) -> np.ndarray:
        """(..., 7) actions in the policy's order -> the suite's (what the robot runs)."""
        return np.asarray(action)[..., [self.action.index(n) for n in ACTION_NAMES]]

    def policy_frame(self, rgb: np.ndarray) -> np.ndarray:
        """An (H, W, 3) uint8 frame at the policy's side (area interpolation, as an image is shrunk)."""
        if self.image_size is None or rgb.shape[:2] == (self.image_size, self.image_size):
            return rgb
        import cv2  # lazily: a config and the episode store load without OpenCV (import cost)

        return cv2.resize(rgb, (self.image_size, self.image_size), interpolation=cv2.INTER_AREA)


def feature_problems(inputs: dict[str, tuple[int, ...]], action: tuple[int, ...] | None, *, state_dim: int,
                     action_dim: int, image_keys: tuple[str, ...], image_size: int | None = None,
                     env_state_dim: int | None = None, size_key: str = "sim.image_size",
                     state_key: str | None = None) -> list[str]:  # fmt: skip
    """What a LeRobot policy's declared features ask that the suite does not give, one line per feature (empty
    when it fits). `inputs`: each input feature's shape; `image_keys`: the inputs that are camera frames (each is
    given the suite's camera, (3, image_size, image_size)); `image_size`/`env_state_dim`: checked when known.
    `size_key`, `state_key`: the settings a mismatch is fixed by (generator.features' when a map is in use)."""
    problems = []
    if OBS_STATE in inputs and tuple(inputs[OBS_STATE]) != (state_dim,):
        fix = f": set {state_key} to the {inputs[OBS_STATE][0]} components it reads" if state_key else ""
        problems.append(f"{OBS_STATE} has shape {tuple(inputs[OBS_STATE])}; this suite's state is ({state_dim},)"
                        + fix)  # fmt: skip
    if OBS_ENV_STATE in inputs and env_state_dim is not None and tuple(inputs[OBS_ENV_STATE]) != (env_state_dim,):
        problems.append(f"{OBS_ENV_STATE} has shape {tuple(inputs[OBS_ENV_STATE])}; its veritas_encoder.json "
                        f"computes ({env_state_dim},)")  # fmt: skip
    for key in image_keys:
        shape = tuple(inputs[key])
        if len(shape) != 3 or shape[0] != 3:
            problems.append(f"{key} has shape {shape}; the suite's camera gives RGB frames (3, H, W)")
        elif image_size is not None and shape[1:] != (image_size, image_size):
            fix = f"set {size_key}: {shape[1]}" if shape[1] == shape[2] else "the suite's frames are square"
            problems.append(f"{key} has shape {shape}; the suite gives (3, {image_size}, {image_size}): {fix}")
    unknown = sorted(set(inputs) - {OBS_STATE, OBS_ENV_STATE, *image_keys})
    if unknown:
        problems.append(f"inputs this suite does not provide: {', '.join(unknown)}")
    if action is None or tuple(action) != (action_dim,):
        problems.append(f"action has shape {None if action is None else tuple(action)}; this suite's robot takes "
                        f"({action_dim},)")  # fmt: skip
    return problems


@dataclass
class Demo:
    task: str
    instruction: str
    seed: int
    states: np.ndarray  # (T, 7) observation before each action
    env_states: np.ndarray  # (T, D)
    actions: np.ndarray  # (T, 7) as executed
    grounding: tuple[int, int] | None = None  # (source slot, target slot) with the scene encoder
    frames_png: list[bytes] | None = None  # the camera frame before each action, for a policy that reads pixels
    grounding_px: np.ndarray | None = None  # (T, 6) per frame (GROUNDING_PX_FILE), with the frames
