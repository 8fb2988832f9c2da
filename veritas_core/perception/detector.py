"""Detector and tracker interfaces, and the embedded implementations (colour segmentation, per-frame tracking).

A detector maps an RGB frame and object names to boxes and centres; the paper uses Gemini / SAM detections,
the embedded suite the colour detector (`color_detector`), which knows the suite's objects by hue. The tracker
feeds the VLM-constraints and heuristic verifiers every frame: re-detecting per frame is enough here (0.3 ms per
frame for five colours), and a lost object keeps its last seen box, as a tracker coasting through an occlusion.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from veritas_core.perception.color_detector import HSV_WINDOWS, detect_objects


@dataclass(frozen=True)
class ObjectDetection:
    name: str
    visible: bool
    box: tuple[float, float, float, float]  # u0, v0, u1, v1 pixels
    center: tuple[float, float]  # pixels
    area_px: float
    thin_end: tuple[float, float] | None = None  # unit pixel direction toward an elongated mask's thin tail
    axis_angle: float = 0.0  # principal axis angle in the image, radians (0 when unknown)
    elongation: float = 0.0  # 0 for a disc, toward 1 for a stick

    @property
    def scale_px(self) -> float:
        u0, v0, u1, v1 = self.box
        return max(0.5 * float(np.hypot(u1 - u0, v1 - v0)), 1.0)


class Detector(Protocol):
    known_objects: tuple[str, ...]

    def detect(self, rgb: np.ndarray, names: tuple[str, ...]) -> dict[str, ObjectDetection]: ...


class Tracker(Protocol):
    def reset(self, rgb: np.ndarray, names: tuple[str, ...]) -> dict[str, ObjectDetection]: ...

    def update(self, rgb: np.ndarray) -> dict[str, ObjectDetection]: ...


class ColorDetector:
    """The embedded detector: HSV colour masks of the suite's objects."""

    known_objects: tuple[str, ...] = tuple(HSV_WINDOWS)

    def detect(self, rgb: np.ndarray, names: tuple[str, ...]) -> dict[str, ObjectDetection]:
        unknown = [n for n in names if n not in HSV_WINDOWS]
        if unknown:
            raise KeyError(f"the colour detector does not know {unknown}; it knows {list(HSV_WINDOWS)}")
        out = {}
        for name, d in detect_objects(rgb, tuple(names)).items():
            center = (float(d.centroid[0]), float(d.centroid[1])) if d.visible else (np.nan, np.nan)
            out[name] = ObjectDetection(name, d.visible, tuple(float(b) for b in d.box), center, d.area_px,
                                        d.thin_end, d.axis_angle, d.elongation)  # fmt: skip
        return out


class PerFrameTracker:
    """Re-detects every frame; an object not found keeps its last detection (marked not visible)."""

    def __init__(self, detector: Detector | None = None) -> None:
        self.detector = detector or ColorDetector()
        self.names: tuple[str, ...] = ()
        self.last: dict[str, ObjectDetection] = {}

    def reset(self, rgb: np.ndarray, names: tuple[str, ...]) -> dict[str, ObjectDetection]:
        self.names, self.last = tuple(names), {}
        return self.update(rgb)

    def update(self, rgb: np.ndarray) -> dict[str, ObjectDetection]:
        for name, d in self.detector.detect(rgb, self.names).items():
            if d.visible:
                self.last[name] = d
            elif name in self.last:
                prev = self.last[name]
                self.last[name] = ObjectDetection(name, False, prev.box, prev.center, prev.area_px)
            else:
                self.last[name] = d
        return dict(self.last)
