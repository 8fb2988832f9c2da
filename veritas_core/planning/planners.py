"""Planners: once per episode, the first frame and the instruction -> a `Plan` (objects, pixel trace, reference
plan). `OfflinePlanner` is the embedded default and a stand-in for a VLM; `VLMPlanner` asks an OpenAI-compatible
endpoint with the paper's prompts. Both emit the same JSON through the same validation (`repair.py`).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np

from veritas_core.envs.camera import PinholeCamera
from veritas_core.perception.detector import ColorDetector, Detector
from veritas_core.perception.grounding import ground_instruction
from veritas_core.planning import prompts
from veritas_core.planning.repair import validate_objects, validate_reference_plan, validate_trace
from veritas_core.planning.trace import Plan, PlanRejected, SceneObject
from veritas_core.planning.vlm_client import ChatCompletionsClient, image_sha256


@dataclass(frozen=True)
class PlanningFrame:
    """What a planner may use: the first camera frame, the instruction, the verifier camera's calibration and
    the robot's own end-effector position (proprioception). Never the simulator's object state."""

    rgb: np.ndarray
    instruction: str
    camera: PinholeCamera | None = None
    ee_position: np.ndarray | None = None

    @property
    def image_size(self) -> tuple[int, int]:
        return int(self.rgb.shape[1]), int(self.rgb.shape[0])


class Planner(Protocol):
    name: str
    stand_in: bool

    def plan(self, frame: PlanningFrame) -> Plan: ...


PLANNER_REGISTRY: dict[str, type] = {}


def register_planner(name: str):
    def decorator(cls: type) -> type:
        if name in PLANNER_REGISTRY:
            raise ValueError(f"planner {name!r} is already registered")
        cls.name = name
        PLANNER_REGISTRY[name] = cls
        return cls

    return decorator


# The offline planner's imagined end-effector path, metres above the table. A VLM draws such a path from
# common sense; these are the stand-in's common sense, not read from the simulator.
HOVER_Z, GRASP_Z, CARRY_Z = 0.10, 0.02, 0.13
PLACE_CLEARANCE = 0.04
TARGET_TOP_Z = {"basket": 0.05, "yellow_cube": 0.03, "green_cube": 0.03}  # a flat target (plate, towel): 0.01
OBJECT_PLANE_Z = 0.012


@register_planner("offline")
class OfflinePlanner:
    """Stand-in for a VLM: grammar grounding + colour detection + back-projection + an imagined gripper path.

    The path is the one a person would sketch: from the gripper, above the source, down to it (close), up, across
    above the target, down (open), and back up; projected to pixels with the camera calibration and emitted as
    the paper's trace JSON with the two optional fields (gripper event, height above the table).
    """

    stand_in = True

    def __init__(self, detector: Detector | None = None, tol_fraction: float = 0.06) -> None:
        self.detector = detector or ColorDetector()
        self.tol_fraction = tol_fraction

    def _objects(self, frame: PlanningFrame) -> tuple[SceneObject, SceneObject]:
        grounded = ground_instruction(frame.instruction)
        found = self.detector.detect(frame.rgb, (grounded.source, grounded.target))
        out = []
        for role, name in (("source", grounded.source), ("target", grounded.target)):
            d = found[name]
            if not d.visible:
                raise PlanRejected(f"the {role} ({name}) is not visible in the first frame")
            out.append(SceneObject(name, role, d.box, d.center))
        return out[0], out[1]

    def trace_reply(self, frame: PlanningFrame, source: SceneObject, target: SceneObject) -> str:
        if frame.camera is None or frame.ee_position is None:
            raise PlanRejected("the offline planner needs the camera calibration and the end-effector position")
        cam = frame.camera
        src = cam.backproject_to_plane(np.array(source.center), OBJECT_PLANE_Z)
        tgt = cam.backproject_to_plane(np.array(target.center), OBJECT_PLANE_Z)
        place_z = TARGET_TOP_Z.get(target.name, 0.01) + PLACE_CLEARANCE
        ee = np.asarray(frame.ee_position, dtype=float)
        path = [  # (xyz, tolerance factor, min_hold, skippable, gripper event)
            (ee, 1.5, 1, False, None),
            ((src[0], src[1], HOVER_Z), 1.0, 1, True, None),
            ((src[0], src[1], GRASP_Z), 0.8, 2, False, "close"),
            ((src[0], src[1], CARRY_Z), 1.2, 1, True, None),
            ((tgt[0], tgt[1], CARRY_Z), 1.2, 1, True, None),
            ((tgt[0], tgt[1], place_z), 1.0, 1, False, "open"),
            ((tgt[0], tgt[1], CARRY_Z), 1.5, 1, False, None),
        ]
        points = np.array([p[0] for p in path], dtype=float)
        pixels, _ = cam.project(points)
        tol = self.tol_fraction * max(frame.image_size)
        waypoints = [
            {"uv": [round(float(u), 1), round(float(v), 1)], "tol_px": round(tol * f, 1), "min_hold": hold,
             "skippable": skip, "weight": 1.0, "gripper": grip, "height_m": round(float(xyz[2]), 3)}
            for (u, v), (xyz, f, hold, skip, grip) in zip(pixels, path, strict=True)
        ]  # fmt: skip
        notes = f"offline stand-in for a VLM: {source.name} -> {target.name}"
        return json.dumps({"waypoints": waypoints, "confidence": 1.0, "notes": notes})

    @staticmethod
    def reference_reply() -> str:
        waypoints = [
            {"ref": "role:source", "tol_norm": 1.5, "min_hold": 1, "skippable": False},
            {"ref": "role:source", "tol_norm": 0.6, "min_hold": 2, "skippable": False},
            {"ref": "midpoint(role:source,role:target)", "tol_norm": 2.0, "min_hold": 1, "skippable": True},
            {"ref": "role:target", "tol_norm": 1.0, "min_hold": 1, "skippable": False},
            {"ref": "role:target", "tol_norm": 0.6, "min_hold": 2, "skippable": False},
        ]
        return json.dumps({"waypoints": waypoints})

    def plan(self, frame: PlanningFrame) -> Plan:
        source, target = self._objects(frame)
        trace = validate_trace(self.trace_reply(frame, source, target), frame.image_size)
        reference = validate_reference_plan(self.reference_reply(), {source.name, target.name})
        return Plan(frame.instruction, (source, target), trace, reference, self.name, True,
                    {"image_hash": image_sha256(frame.rgb)})  # fmt: skip


def box_center(box) -> tuple[float, float]:
    return ((box[0] + box[2]) / 2, (box[1] + box[3]) / 2)


@register_planner("openai")
class VLMPlanner:
    """A real VLM over an OpenAI-compatible endpoint, with the paper's two-call scheme (objects, then trace) and,
    for the constraints verifier, the paper's reference-plan prompt."""

    stand_in = False

    def __init__(
        self,
        client: ChatCompletionsClient,
        *,
        extended_prompt: bool = False,
        detector: Detector | None = None,
        want_reference: bool = True,
    ) -> None:
        self.client = client
        self.extended_prompt = extended_prompt
        self.detector = detector
        self.want_reference = want_reference

    def _objects(self, frame: PlanningFrame) -> tuple[list[dict], dict]:
        width, height = frame.image_size
        prompt = prompts.OBJECTS_PROMPT.format(instruction=frame.instruction, width=width, height=height)
        reply = self.client.complete(prompt, frame.rgb, call="objects", prompt_version=prompts.OBJECTS_PROMPT_VERSION,
                                     instruction=frame.instruction)  # fmt: skip
        objects = validate_objects(reply.text, frame.image_size)
        if self.detector is not None:  # the detector's boxes, where it knows the object, beat the VLM's
            known = tuple(o["name"] for o in objects if o["name"] in self.detector.known_objects)
            for name, d in self.detector.detect(frame.rgb, known).items() if known else ():
                if d.visible:
                    next(o for o in objects if o["name"] == name)["box"] = list(d.box)
        missing = [o["name"] for o in objects if o["box"] is None and o["role"] != "other"]
        if missing:
            raise PlanRejected(f"no box for {missing}: the VLM gave none and no detector knows them")
        return objects, {"objects_cached": reply.cached, "objects_attempts": reply.attempts}

    def plan(self, frame: PlanningFrame) -> Plan:
        objects, meta = self._objects(frame)
        scene = tuple(
            SceneObject(o["name"], o["role"], tuple(o["box"]), box_center(o["box"]))
            for o in objects
            if o["box"] is not None
        )
        context = prompts.detections_context([{"name": o.name, "role": o.role, "box": list(o.box)} for o in scene])
        text, version = prompts.trace_prompt(frame.instruction, extended=self.extended_prompt)
        reply = self.client.complete(text + context, frame.rgb, call="trace", prompt_version=version,
                                     instruction=frame.instruction, extra=context)  # fmt: skip
        trace = validate_trace(reply.text, frame.image_size)
        meta |= {"trace_cached": reply.cached, "trace_attempts": reply.attempts, "image_hash": image_sha256(frame.rgb)}
        reference = None
        if self.want_reference:
            ref_reply = self.client.complete(prompts.CONSTRAINTS_PROMPT + context, frame.rgb, call="constraints",
                                             prompt_version=prompts.CONSTRAINTS_PROMPT_VERSION,
                                             instruction=frame.instruction, extra=context)  # fmt: skip
            reference = validate_reference_plan(ref_reply.text, {o.name for o in scene})
        return Plan(frame.instruction, scene, trace, reference, self.name, False, meta)


def make_planner(config, cache_dir: str | Path | None = None) -> Planner:
    """The planner a `PlannerConfig` names."""
    if config.kind == "offline":
        return OfflinePlanner()
    if config.kind == "openai":
        client = ChatCompletionsClient(
            config.base_url, config.model, api_key_env=config.api_key_env, timeout_s=config.timeout_s,
            max_retries=config.max_retries, json_mode=config.json_mode,
            cache_dir=cache_dir if config.cache else None,
        )  # fmt: skip
        return VLMPlanner(client, extended_prompt=config.extended_prompt, detector=ColorDetector())
    raise ValueError(f"unknown planner kind {config.kind!r}; registered: {sorted(PLANNER_REGISTRY)}")
