"""What the embedded policy sees: proprioception, plus an `observation.environment_state` vector made from the
camera image and the instruction.

LeRobot's diffusion policy has no language input, and its image path (a ResNet) is far too slow to train on two
CPU cores in minutes. So the camera frame goes through a fixed, parameter-free encoder instead: the colour detector
(`perception.color_detector`) finds each object in the frame; its centroid is back-projected through the calibrated
camera onto the table plane and expressed relative to the end effector (from proprioception), giving per object
(visible, dx, dy, cos 2a, sin 2a) with a the image principal axis angle times its elongation. Pixel coordinates
alone were tried first: the policy then learned the motion pattern but not where to go (0% success, descending
wherever it was). The instruction becomes a hashed bag-of-words vector
(signed feature hashing of its lower-cased words). Everything comes from the image and the text: no privileged
simulator state. The hashing needs no model download, works for any instruction string, keeps the four suite
instructions well apart (a test checks it), and an unseen instruction that shares words with a known one lands
near it, as a text embedding would. The encoder's parameters are saved with the checkpoint
(`veritas_encoder.json`) so that a checkpoint always reads the features it was trained on.
"""

from __future__ import annotations

import hashlib
import json
import re
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from veritas_core.envs.camera import PinholeCamera
from veritas_core.perception.color_detector import HSV_WINDOWS, detect_objects

ENCODER_FILE = "veritas_encoder.json"
PER_OBJECT = 5  # visible, dx, dy, cos 2a * e, sin 2a * e
OBJECT_PLANE_Z = 0.012  # typical height of an object's visible centre above the table
RELATIVE_SCALE = 5.0  # metres -> about unit range over the workspace


@dataclass(frozen=True)
class FeatureEncoder:
    camera: PinholeCamera
    objects: tuple[str, ...] = tuple(HSV_WINDOWS)
    instruction_dim: int = 16
    version: int = 2

    @property
    def dim(self) -> int:
        return self.instruction_dim + PER_OBJECT * len(self.objects)

    def instruction_embedding(self, instruction: str) -> np.ndarray:
        vector = np.zeros(self.instruction_dim)
        for word in re.findall(r"[a-z]+", instruction.lower()):
            digest = int.from_bytes(hashlib.blake2b(word.encode(), digest_size=8).digest(), "little")
            vector[digest % self.instruction_dim] += 1.0 if (digest >> 32) & 1 else -1.0
        norm = np.linalg.norm(vector)
        return vector / norm if norm > 0 else vector

    def object_features(self, rgb: np.ndarray, ee_position: np.ndarray) -> np.ndarray:
        detections = detect_objects(rgb, self.objects)
        features = np.zeros((len(self.objects), PER_OBJECT))
        for i, name in enumerate(self.objects):
            d = detections[name]
            if d.visible:
                on_table = self.camera.backproject_to_plane(d.centroid, OBJECT_PLANE_Z)
                relative = (on_table[:2] - ee_position[:2]) * RELATIVE_SCALE
                axis = np.array([np.cos(2 * d.axis_angle), np.sin(2 * d.axis_angle)]) * d.elongation
                features[i] = (1.0, *relative, *axis)
        return features.ravel()

    def environment_state(self, rgb: np.ndarray, instruction: str, ee_position: np.ndarray) -> np.ndarray:
        """(dim,) float32: the instruction embedding, then the per-object features."""
        if rgb is None:
            raise ValueError("the embedded policy needs the camera frame: create the env with render=True")
        objects = self.object_features(rgb, np.asarray(ee_position))
        return np.concatenate([self.instruction_embedding(instruction), objects]).astype(np.float32)

    def to_dict(self) -> dict:
        return {**asdict(self), "camera": self.camera.to_dict()}

    def save(self, folder: str | Path) -> Path:
        path = Path(folder) / ENCODER_FILE
        path.write_text(json.dumps(self.to_dict(), indent=2))
        return path

    @classmethod
    def load(cls, folder: str | Path) -> FeatureEncoder | None:
        """The encoder saved beside a checkpoint, or None for checkpoints that take raw observations."""
        path = Path(folder) / ENCODER_FILE
        if not path.is_file():
            return None
        payload = json.loads(path.read_text())
        return cls(camera=PinholeCamera.from_dict(payload["camera"]), objects=tuple(payload["objects"]),
                   instruction_dim=payload["instruction_dim"], version=payload["version"])  # fmt: skip
