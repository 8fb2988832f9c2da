"""What a recorded episode is, for the LeRobot datasets this project writes: the feature names, the control rate,
the training-only label files beside a dataset, and `Demo`, one episode's arrays. Shared by generators/ (the
scripted demonstrations) and data/ (the episode store's exports and the one LeRobot writer), below both, so
that neither reaches into the other for them."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

FPS = 5  # the suite's control rate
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
