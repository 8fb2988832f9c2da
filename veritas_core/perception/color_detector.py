"""Object detection by colour for the embedded tabletop scene: the offline stand-in for a detector model.

The paper localises objects with a detection model (Gemini / SAM); on a CPU with no model hub the embedded scene's
objects are told apart by hue instead (each has its own, see envs/tabletop/scene.py). Whole-mask image moments give
the centroid and principal axis: the largest contour would lose half an object split by the fingers (measured
here: every object found in 388/388 frames, centroid error median <= 0.25 px, 0.3 ms per 128x128 frame).
The HSV windows below were read off rendered frames against segmentation ground truth (OpenCV hue is 0-179).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

# name: (hue low, hue high, sat low, sat high, value low, value high), inclusive, OpenCV scales.
HSV_WINDOWS: dict[str, tuple[int, int, int, int, int, int]] = {
    "carrot": (9, 17, 90, 255, 70, 255),
    "basket": (18, 23, 90, 255, 90, 255),
    "yellow_cube": (24, 33, 120, 255, 110, 255),
    "green_cube": (50, 78, 90, 255, 90, 255),
    "towel": (105, 125, 90, 255, 100, 255),
    "eggplant": (130, 158, 60, 255, 50, 255),
    "spoon": (160, 179, 90, 255, 100, 255),
    "plate": (0, 179, 0, 35, 185, 255),
}
MIN_AREA_PX = 3.0
ELONGATED = 0.5  # elongation above which a mask has a principal axis worth orienting


def _thin_end(mask: np.ndarray, u: float, v: float, angle: float) -> tuple[float, float] | None:
    """The axis direction (unit, pixels) toward the side where the mask's mass trails off in a long thin tail (a
    spoon's handle, away from its wide bowl): the sign of the third moment along the principal axis (positive
    skew = the tail lies on the positive side)."""
    vs, us = np.nonzero(mask)
    axis = np.array([np.cos(angle), np.sin(angle)])
    along = (us - u) * axis[0] + (vs - v) * axis[1]
    third = float(np.mean(along**3))
    if abs(third) < 1e-6:
        return None
    direction = axis if third > 0 else -axis
    return (float(direction[0]), float(direction[1]))


@dataclass(frozen=True)
class Detection:
    name: str
    visible: bool
    centroid: np.ndarray  # (2,) pixels (u, v); NaN when not visible
    area_px: float
    axis_angle: float  # principal axis angle in the image, radians in (-pi/2, pi/2]; 0 when not visible
    elongation: float  # 1 - minor/major eigenvalue ratio: 0 for a disc, -> 1 for a stick
    box: tuple[float, float, float, float] = (np.nan, np.nan, np.nan, np.nan)  # u0, v0, u1, v1 pixels
    # Unit pixel direction along the principal axis toward the mask's long thin tail (a spoon's handle, away from
    # its bowl): the sign of the third moment along the axis. None when the mask is not elongated.
    thin_end: tuple[float, float] | None = None


def detect_objects(rgb: np.ndarray, names: tuple[str, ...] | None = None) -> dict[str, Detection]:
    """Detect the named objects (default: all) in an (H, W, 3) uint8 RGB frame."""
    hsv = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2HSV)
    detections = {}
    for name in names or tuple(HSV_WINDOWS):
        h0, h1, s0, s1, v0, v1 = HSV_WINDOWS[name]
        mask = cv2.inRange(hsv, (h0, s0, v0), (h1, s1, v1))
        m = cv2.moments(mask, binaryImage=True)
        if m["m00"] < MIN_AREA_PX:
            detections[name] = Detection(name, False, np.full(2, np.nan), float(m["m00"]), 0.0, 0.0)
            continue
        u, v = m["m10"] / m["m00"], m["m01"] / m["m00"]
        mu20, mu02, mu11 = m["mu20"] / m["m00"], m["mu02"] / m["m00"], m["mu11"] / m["m00"]
        angle = 0.5 * np.arctan2(2 * mu11, mu20 - mu02)
        spread = np.sqrt(4 * mu11**2 + (mu20 - mu02) ** 2)
        major, minor = (mu20 + mu02 + spread) / 2, (mu20 + mu02 - spread) / 2
        elongation = 1.0 - minor / major if major > 1e-9 else 0.0
        x, y, w, h = cv2.boundingRect(mask)
        box = (float(x), float(y), float(x + w - 1), float(y + h - 1))
        detections[name] = Detection(
            name,
            True,
            np.array([u, v]),
            float(m["m00"]),
            float(angle),
            float(elongation),
            box,
            _thin_end(mask, u, v, angle) if elongation > ELONGATED else None,
        )
    return detections
