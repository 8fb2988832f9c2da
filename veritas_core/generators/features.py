"""What the embedded policy sees: proprioception, plus an `observation.environment_state` vector made from the
camera image and the instruction.

LeRobot's policies that fit two CPU cores have no language input, and an image backbone (a ResNet) is far too slow
to train here in minutes. So the camera frame goes through a fixed, parameter-free encoder instead:
1. the instruction is grounded (`perception.grounding`): the object to move and the place it goes;
2. the colour detector (`perception.color_detector`) finds those two objects in the frame; each centroid is
   back-projected through the calibrated camera onto the table plane and expressed relative to the end effector
   (from proprioception), giving per object (visible, dx, dy, cos 2a * e, sin 2a * e) with a the image principal
   axis angle and e its elongation;
3. the instruction also becomes a hashed bag-of-words vector (signed feature hashing of its lower-cased words),
   which tells the tasks apart (a basket needs a higher carry than a towel).
Everything comes from the image and the text: no privileged simulator state. What was tried and measured first:
pixel coordinates alone (the policy learned the motion pattern but not where to go: 0% success); all eight
objects' features (held-out action error above the action variance at 20 demos per task: the policy cannot learn
to ignore distractors from so few demonstrations; 0% success). The encoder's parameters are saved with the
checkpoint (`veritas_encoder.json`) so that a checkpoint always reads the features it was trained on.

`kind: scene` is the generalist's input (issue: a policy that must learn grounding): no lexicon. The instruction
becomes up to SCENE_TOKENS hashed word ids, and every object the detector knows gets a slot, in a fixed order:
(visible, dx, dy, cos 2a * e, sin 2a * e, size, class one-hot). Which slot the instruction means is left to the
policy (flow_policy's SceneConditioner attends from the instruction over the slots).

`kind: pixels` is the camera-first generalist's: the environment state is the instruction's word ids and where the
end effector stands over the table as the camera sees it (proprioception through the camera's calibration: the
pixel of the point on the object plane below the tool centre), and the camera frame itself is a policy input
(`observation.images.front`, read by flow_policy's PixelConditioner, a small convolutional encoder trained from
scratch). No detector, no slots, no object identities: which pixels the instruction means is learned from the
frames. The end effector's pixel is what lets the policy steer by where a found object is relative to the hand,
as the scene encoder's slots give it in metres.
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
from veritas_core.perception.grounding import ground_instruction

ENCODER_FILE = "veritas_encoder.json"
PER_OBJECT = 5  # visible, dx, dy, cos 2a * e, sin 2a * e
SLOTS = ("source", "target")
OBJECT_PLANE_Z = 0.012  # typical height of an object's visible centre above the table
RELATIVE_SCALE = 5.0  # metres -> about unit range over the workspace
VERSION = 3
SCENE_TOKENS = 12  # words kept of an instruction (the corpus's longest phrasing has 10)
SCENE_VOCAB = 256  # hashed word ids 1..255; 0 pads
SCENE_CLASSES = tuple(HSV_WINDOWS)  # the slot order: one slot per object the detector knows
SLOT_DIM = 6 + len(SCENE_CLASSES)  # visible, dx, dy, cos 2a * e, sin 2a * e, size, class one-hot
KINDS = ("grounded", "scene", "pixels")
IMAGE_KEYPOINTS = 16  # the pixel encoder's spatial soft-argmax points (flow_policy's PixelConditioner)


def _word_hash(word: str) -> int:
    """A stable 64-bit hash of a word (Python's hash() is salted per process)."""
    return int.from_bytes(hashlib.blake2b(word.encode(), digest_size=8).digest(), "little")


@dataclass(frozen=True)
class FeatureEncoder:
    camera: PinholeCamera
    instruction_dim: int = 16
    version: int = VERSION
    kind: str = "grounded"  # or "scene", "pixels" (module docstring)

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"feature encoder kind must be one of {', '.join(KINDS)}, got {self.kind!r}")

    @property
    def reads_frames(self) -> bool:
        """The policy takes the camera frame itself as an input (beside this encoder's vector)."""
        return self.kind == "pixels"

    @property
    def dim(self) -> int:
        if self.kind == "pixels":
            return SCENE_TOKENS + 2
        if self.kind == "scene":
            return SCENE_TOKENS + SLOT_DIM * len(SCENE_CLASSES)
        return self.instruction_dim + PER_OBJECT * len(SLOTS)

    def policy_arguments(self) -> dict[str, str]:
        """What veritas_flow must know to read this encoder's vector (--policy.<key> for lerobot-train)."""
        if self.kind == "pixels":
            return {"scene_tokens": str(SCENE_TOKENS), "vocab_size": str(SCENE_VOCAB),
                    "image_keypoints": str(IMAGE_KEYPOINTS)}  # fmt: skip
        if self.kind != "scene":
            return {}
        return {"scene_tokens": str(SCENE_TOKENS), "scene_slots": str(len(SCENE_CLASSES)),
                "slot_dim": str(SLOT_DIM), "vocab_size": str(SCENE_VOCAB)}  # fmt: skip

    @staticmethod
    def word_ids(instruction: str) -> np.ndarray:
        """(SCENE_TOKENS,) hashed word ids in 1..SCENE_VOCAB-1, zero-padded (a stable hash: no vocabulary file)."""
        ids = np.zeros(SCENE_TOKENS)
        words = re.findall(r"[a-z]+", instruction.lower())[:SCENE_TOKENS]
        for i, word in enumerate(words):
            ids[i] = 1 + _word_hash(word) % (SCENE_VOCAB - 1)
        return ids

    def hand_pixel(self, ee_position: np.ndarray) -> np.ndarray:
        """(u, v) in [-1, 1], the detector's pixel convention (demos.GROUNDING_PX_FILE): the point on the object
        plane below the tool centre, so a hand right above an object shares its pixel whatever its height."""
        below = np.array([ee_position[0], ee_position[1], OBJECT_PLANE_Z], dtype=np.float64)
        pixel, _ = self.camera.project(below)
        return pixel / np.array([self.camera.width - 1, self.camera.height - 1]) * 2 - 1

    def scene_slots(self, rgb: np.ndarray, ee_position: np.ndarray) -> np.ndarray:
        """(len(SCENE_CLASSES) * SLOT_DIM,) one slot per known object, zeros but the class for one not visible."""
        detections = detect_objects(rgb, SCENE_CLASSES)
        slots = np.zeros((len(SCENE_CLASSES), SLOT_DIM))
        slots[:, 6:] = np.eye(len(SCENE_CLASSES))
        for i, name in enumerate(SCENE_CLASSES):
            d = detections[name]
            if d.visible:
                size = np.sqrt(d.area_px) / rgb.shape[0] * 4.0  # about unit for the largest object
                slots[i, :6] = (*self._seen_object(d, ee_position), size)
        return slots.ravel()

    def _seen_object(self, d, ee_position: np.ndarray) -> tuple[float, ...]:
        """(1, dx, dy, cos 2a * e, sin 2a * e) of a visible detection: its centroid on the table plane relative to
        the end effector, and its principal axis."""
        on_table = self.camera.backproject_to_plane(d.centroid, OBJECT_PLANE_Z)
        relative = (on_table[:2] - ee_position[:2]) * RELATIVE_SCALE
        axis = np.array([np.cos(2 * d.axis_angle), np.sin(2 * d.axis_angle)]) * d.elongation
        return (1.0, *relative, *axis)

    def instruction_embedding(self, instruction: str) -> np.ndarray:
        vector = np.zeros(self.instruction_dim)
        for word in re.findall(r"[a-z]+", instruction.lower()):
            digest = _word_hash(word)
            vector[digest % self.instruction_dim] += 1.0 if (digest >> 32) & 1 else -1.0
        norm = np.linalg.norm(vector)
        return vector / norm if norm > 0 else vector

    def object_features(self, rgb: np.ndarray, objects: tuple[str, ...], ee_position: np.ndarray) -> np.ndarray:
        """(len(objects) * PER_OBJECT,) features of the named objects, zeros for one not visible."""
        detections = detect_objects(rgb, objects)
        features = np.zeros((len(objects), PER_OBJECT))
        for i, name in enumerate(objects):
            if detections[name].visible:
                features[i] = self._seen_object(detections[name], ee_position)
        return features.ravel()

    def environment_state(self, rgb: np.ndarray, instruction: str, ee_position: np.ndarray) -> np.ndarray:
        """(dim,) float32. Grounded: the instruction embedding, then the source's and the target's features (raises
        `GroundingError` for an instruction that names no known source and target). Scene: the word ids, then
        every known object's slot. Pixels: the word ids, then the hand's pixel (`hand_pixel`)."""
        if self.kind == "pixels":  # the frame goes to the policy as it is
            return np.concatenate([self.word_ids(instruction), self.hand_pixel(ee_position)]).astype(np.float32)
        if rgb is None:
            raise ValueError("the embedded policy needs the camera frame: create the env with render=True")
        if self.kind == "scene":
            slots = self.scene_slots(rgb, np.asarray(ee_position))
            return np.concatenate([self.word_ids(instruction), slots]).astype(np.float32)
        grounded = ground_instruction(instruction)
        objects = self.object_features(rgb, (grounded.source, grounded.target), np.asarray(ee_position))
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
        if payload.get("version") != VERSION or "camera" not in payload:
            raise ValueError(
                f"{path} was written by feature encoder version {payload.get('version')}; this code reads version "
                f"{VERSION}: pretrain again (`veritas pretrain`)"
            )
        return cls(camera=PinholeCamera.from_dict(payload["camera"]), instruction_dim=payload["instruction_dim"],
                   kind=payload.get("kind", "grounded"))  # fmt: skip
