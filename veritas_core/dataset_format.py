"""What a recorded episode is, for the LeRobot datasets this project writes: the feature names, the control rate,
the training-only label files beside a dataset, and `Demo`, one episode's arrays. Shared by generators/ (the
scripted demonstrations) and data/ (the episode store's exports and the one LeRobot writer), below both, so
that neither reaches into the other for them."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

FPS = 5  # the suite's control rate
# the robot's layout, as the env gives it and every dataset records it: state (x, y, z, roll, pitch, yaw,
# gripper) and action (dx, dy, dz, droll, dpitch, dyaw, gripper)
STATE_DIM = 7
ACTION_DIM = 7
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


def feature_problems(inputs: dict[str, tuple[int, ...]], action: tuple[int, ...] | None, *, state_dim: int,
                     action_dim: int, image_keys: tuple[str, ...], image_size: int | None = None,
                     env_state_dim: int | None = None) -> list[str]:  # fmt: skip
    """What a LeRobot policy's declared features ask that the suite does not give, one line per feature (empty
    when it fits). `inputs`: each input feature's shape; `image_keys`: the inputs that are camera frames (each is
    given the suite's camera, (3, image_size, image_size)); `image_size`/`env_state_dim`: checked when known."""
    problems = []
    if OBS_STATE in inputs and tuple(inputs[OBS_STATE]) != (state_dim,):
        problems.append(f"{OBS_STATE} has shape {tuple(inputs[OBS_STATE])}; this suite's state is ({state_dim},)")
    if OBS_ENV_STATE in inputs and env_state_dim is not None and tuple(inputs[OBS_ENV_STATE]) != (env_state_dim,):
        problems.append(f"{OBS_ENV_STATE} has shape {tuple(inputs[OBS_ENV_STATE])}; its veritas_encoder.json "
                        f"computes ({env_state_dim},)")  # fmt: skip
    for key in image_keys:
        shape = tuple(inputs[key])
        if len(shape) != 3 or shape[0] != 3:
            problems.append(f"{key} has shape {shape}; the suite's camera gives RGB frames (3, H, W)")
        elif image_size is not None and shape[1:] != (image_size, image_size):
            problems.append(f"{key} has shape {shape}; the suite renders (3, {image_size}, {image_size}): set "
                            f"sim.image_size: {shape[1]}" if shape[1] == shape[2] else "a square frame")  # fmt: skip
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
