"""One MCAP file per episode that Foxglove opens: the camera as foxglove.CompressedImage, the trace and the N
candidate paths (the chosen one distinct) as foxglove.ImageAnnotations, the end-effector pose as
foxglove.FrameTransform, per-decision scores as JSON, and file metadata (episode id, config hash). Messages are
JSON-encoded against JSON Schemas named after Foxglove's, which is how Foxglove recognises them; bytes are base64.
The file is written beside its final name and renamed into place when complete.
"""

from __future__ import annotations

import base64
import json
import os
from pathlib import Path

import numpy as np

CONTROL_DT_NS = 200_000_000  # 5 Hz

_TIME = {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}}
_VEC2 = {"type": "object", "properties": {"x": {"type": "number"}, "y": {"type": "number"}}}
_COLOR = {"type": "object", "properties": {k: {"type": "number"} for k in "rgba"}}
SCHEMAS = {
    "foxglove.CompressedImage": {
        "type": "object",
        "properties": {"timestamp": _TIME, "frame_id": {"type": "string"},
                       "data": {"type": "string", "contentEncoding": "base64"}, "format": {"type": "string"}},
    },
    "foxglove.ImageAnnotations": {
        "type": "object",
        "properties": {
            "circles": {"type": "array", "items": {"type": "object", "properties": {
                "timestamp": _TIME, "position": _VEC2, "diameter": {"type": "number"}, "thickness": {"type": "number"},
                "fill_color": _COLOR, "outline_color": _COLOR}}},
            "points": {"type": "array", "items": {"type": "object", "properties": {
                "timestamp": _TIME, "type": {"type": "integer"}, "points": {"type": "array", "items": _VEC2},
                "outline_color": _COLOR, "outline_colors": {"type": "array", "items": _COLOR},
                "fill_color": _COLOR, "thickness": {"type": "number"}}}},
            "texts": {"type": "array", "items": {"type": "object"}},
        },
    },
    "foxglove.FrameTransform": {
        "type": "object",
        "properties": {"timestamp": _TIME, "parent_frame_id": {"type": "string"}, "child_frame_id": {"type": "string"},
                       "translation": {"type": "object", "properties": {k: {"type": "number"} for k in "xyz"}},
                       "rotation": {"type": "object", "properties": {k: {"type": "number"} for k in "xyzw"}}},
    },
    "veritas.Decision": {
        "type": "object",
        "properties": {"decision": {"type": "integer"}, "chosen": {"type": "integer"},
                       "scores": {"type": "array", "items": {"type": "number"}}},
    },
}  # fmt: skip
TOPICS = {
    "/camera": "foxglove.CompressedImage",
    "/trace": "foxglove.ImageAnnotations",
    "/candidates": "foxglove.ImageAnnotations",
    "/ee": "foxglove.FrameTransform",
    "/decision": "veritas.Decision",
}
LINE_STRIP = 3


def _stamp(t: int) -> dict:
    ns = t * CONTROL_DT_NS
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def _color(r, g, b, a=1.0) -> dict:
    return {"r": r, "g": g, "b": b, "a": a}


def _quat_from_rpy(rpy) -> dict:
    cr, sr = np.cos(rpy[0] / 2), np.sin(rpy[0] / 2)
    cp, sp = np.cos(rpy[1] / 2), np.sin(rpy[1] / 2)
    cy, sy = np.cos(rpy[2] / 2), np.sin(rpy[2] / 2)
    return {"w": cr * cp * cy + sr * sp * sy, "x": sr * cp * cy - cr * sp * sy, "y": cr * sp * cy + sr * cp * sy,
            "z": cr * cp * sy - sr * sp * cy}  # fmt: skip


def write_episode_mcap(path: str | Path, record, camera, metadata: dict[str, str]) -> Path:
    """Write `record` (a steering.EpisodeRecord with its step rows) as MCAP at `path`; returns the path."""
    from mcap.writer import Writer

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    with tmp.open("wb") as stream:
        writer = Writer(stream)
        writer.start(profile="", library="veritas-flywheel")
        schema_ids = {name: writer.register_schema(name, "jsonschema", json.dumps(s).encode())
                      for name, s in SCHEMAS.items()}  # fmt: skip
        channels = {
            topic: writer.register_channel(topic, "json", schema_ids[schema]) for topic, schema in TOPICS.items()
        }

        def put(topic: str, t: int, payload: dict) -> None:
            ns = t * CONTROL_DT_NS
            writer.add_message(channels[topic], log_time=ns, publish_time=ns, data=json.dumps(payload).encode())

        trace = (record.plan or {}).get("trace", {}).get("waypoints", [])
        trace_message = {
            "circles": [{"timestamp": _stamp(0), "position": {"x": w["uv"][0], "y": w["uv"][1]},
                         "diameter": 2 * w["tol_px"], "thickness": 1.0, "fill_color": _color(0, 0, 0, 0),
                         "outline_color": _color(1, 1, 0)} for w in trace],
            "points": [{"timestamp": _stamp(0), "type": LINE_STRIP, "points": [{"x": w["uv"][0], "y": w["uv"][1]}
                        for w in trace], "outline_color": _color(1, 1, 1), "outline_colors": [],
                        "fill_color": _color(0, 0, 0, 0), "thickness": 1.0}] if trace else [],
            "texts": [],
        }  # fmt: skip
        put("/trace", 0, trace_message)
        for step in record.steps:
            t = step["t"]
            if step["frame_png"]:  # an evaluation rendering only its decisions' frames has none between them
                put("/camera", t, {"timestamp": _stamp(t), "frame_id": "verifier_camera", "format": "png",
                                   "data": base64.b64encode(step["frame_png"]).decode()})  # fmt: skip
            state = step["state"]
            put("/ee", t, {"timestamp": _stamp(t), "parent_frame_id": "world", "child_frame_id": "tcp",
                           "translation": dict(zip("xyz", state[:3], strict=True)),
                           "rotation": _quat_from_rpy(state[3:6])})  # fmt: skip
        for d in record.decisions:
            t = d["t"]
            pixels, _ = camera.project(np.asarray(d["candidates_xyz"]))
            strips = []
            for i, path_px in enumerate(pixels):
                chosen = i == d["chosen"]
                strips.append({"timestamp": _stamp(t), "type": LINE_STRIP,
                               "points": [{"x": float(u), "y": float(v)} for u, v in path_px],
                               "outline_color": _color(0, 1, 0) if chosen else _color(1, 0.3, 0.3, 0.6),
                               "outline_colors": [], "fill_color": _color(0, 0, 0, 0),
                               "thickness": 2.0 if chosen else 1.0})  # fmt: skip
            put("/candidates", t, {"circles": [], "points": strips, "texts": []})
            put("/decision", t, {k: d[k] for k in ("decision", "chosen", "scores", "sample_s", "verify_s", "act_s",
                                                   "render_s")})  # fmt: skip
        writer.add_metadata("veritas", {k: str(v) for k, v in metadata.items()})
        writer.finish()
    os.replace(tmp, path)
    return path
