"""The trace overlay: waypoints with their tolerance circles (and the object boxes) drawn on the first frame,
saved as a PNG per episode for people to look at. Upscaled so 128 px frames stay readable."""

from __future__ import annotations

import itertools
from pathlib import Path

import cv2
import numpy as np

from veritas_core.atomic_io import atomic_write_bytes
from veritas_core.images import encode_png
from veritas_core.planning.trace import Plan

ROLE_COLOURS = {"source": (255, 140, 0), "target": (0, 200, 255), "other": (180, 180, 180)}  # RGB


def draw_plan(rgb: np.ndarray, plan: Plan, scale: int = 4, ee_path: np.ndarray | None = None) -> np.ndarray:
    """(H*scale, W*scale, 3) uint8 RGB. `ee_path` (T, 2) pixels, if given, is the executed end-effector path."""
    image = cv2.resize(np.ascontiguousarray(rgb), None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
    s = lambda p: (round((p[0] + 0.5) * scale), round((p[1] + 0.5) * scale))  # noqa: E731
    for o in plan.objects:
        u0, v0, u1, v1 = o.box
        colour = ROLE_COLOURS.get(o.role, ROLE_COLOURS["other"])
        cv2.rectangle(image, s((u0, v0)), s((u1, v1)), colour, 1)
        cv2.putText(image, f"{o.role}:{o.name}", s((u0, v0 - 2)), cv2.FONT_HERSHEY_SIMPLEX, 0.4, colour, 1)
    uv = plan.trace.uv
    for a, b in itertools.pairwise(uv):
        cv2.line(image, s(a), s(b), (255, 255, 255), 1, cv2.LINE_AA)
    for k, w in enumerate(plan.trace.waypoints):
        colour = (120, 255, 120) if w.gripper == "open" else (255, 80, 80) if w.gripper == "close" else (255, 255, 0)
        cv2.circle(image, s(w.uv), max(1, int(w.tol_px * scale)), colour, 1, cv2.LINE_AA)
        cv2.circle(image, s(w.uv), 3, colour, -1)
        cv2.putText(image, str(k), s((w.uv[0] + 1.5, w.uv[1] - 1.5)), cv2.FONT_HERSHEY_SIMPLEX, 0.45, colour, 1)
    if ee_path is not None and len(ee_path) > 1:
        pts = np.array([s(p) for p in ee_path], dtype=np.int32)
        cv2.polylines(image, [pts], False, (255, 0, 255), 1, cv2.LINE_AA)
    label = f"{plan.planner}{' (VLM stand-in)' if plan.stand_in else ''}: {plan.instruction}"
    cv2.putText(image, label[:70], (4, image.shape[0] - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1)
    return image


def save_overlay(path: str | Path, rgb: np.ndarray, plan: Plan, **kwargs) -> Path:
    return atomic_write_bytes(path, encode_png(draw_plan(rgb, plan, **kwargs)))
