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
from veritas_core.planning.trace import Plan, PlanRejected, ReferencePlan, SceneObject
from veritas_core.planning.vlm_client import ChatCompletionsClient, VLMError, image_sha256


@dataclass(frozen=True)
class PlanningFrame:
    """What a planner may use: the first camera frame, the instruction, the verifier camera's calibration and
    the robot's own end-effector position (proprioception). Never the simulator's object state, except for a
    planner marked `privileged` (the oracle reference), which alone is handed the live simulator as `sim`."""

    rgb: np.ndarray
    instruction: str
    camera: PinholeCamera | None = None
    ee_position: np.ndarray | None = None
    sim: object | None = None

    @property
    def image_size(self) -> tuple[int, int]:
        return int(self.rgb.shape[1]), int(self.rgb.shape[0])


class Planner(Protocol):
    name: str
    stand_in: bool  # a stand-in for a VLM (the offline planner): said so in every plan and overlay
    privileged: bool  # reads simulator state (the oracle reference): never a default

    def plan(self, frame: PlanningFrame, reference: bool = True) -> Plan:
        """The episode's plan; `reference` asks for the object-centric reference plan too (only the constraints
        verifier reads it, and a bad one is recorded in the plan's meta, never a reason to reject the trace)."""
        ...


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
# Utensils are grasped by the handle: this far (metres) from the mask's centre toward its thin end. A spoon's mask
# centre sits near the joint of handle and bowl; its handle's middle is about 3.5 cm from there.
HANDLE_GRASP_M = {"spoon": 0.035}
# How close the gripper must come, in metres (`tol_m`): tight where it grasps and places, loose in transit.
TOL_M = {"start": 0.06, "hover": 0.04, "grasp": 0.015, "lift": 0.04, "carry": 0.05, "place": 0.025, "retreat": 0.05}


@register_planner("offline")
class OfflinePlanner:
    """Stand-in for a VLM: grammar grounding + colour detection + back-projection + an imagined gripper path.

    The path is the one a person would sketch: from the gripper, above the source, down to it (close), up, across
    above the target, down (open), and back up; projected to pixels with the camera calibration and emitted as
    the paper's trace JSON with the two optional fields (gripper event, height above the table).
    """

    stand_in = True
    privileged = False

    def __init__(self, detector: Detector | None = None, tol_fraction: float = 0.06) -> None:
        self.detector = detector or ColorDetector()
        self.tol_fraction = tol_fraction

    def _objects(self, frame: PlanningFrame):
        grounded = ground_instruction(frame.instruction)
        found = self.detector.detect(frame.rgb, (grounded.source, grounded.target))
        out = []
        for role, name in (("source", grounded.source), ("target", grounded.target)):
            d = found[name]
            if not d.visible:
                raise PlanRejected(f"the {role} ({name}) is not visible in the first frame")
            out.append(SceneObject(name, role, d.box, d.center))
        return out[0], out[1], found[grounded.source]

    def grasp_point(self, cam: PinholeCamera, source: SceneObject, detection=None) -> np.ndarray:
        """Where on the table the gripper closes: the mask's centre, or for a utensil its handle (along the
        principal axis toward the mask's thin end, which the detector reports)."""
        centre = cam.backproject_to_plane(np.array(source.center), OBJECT_PLANE_Z)
        offset = HANDLE_GRASP_M.get(source.name)
        thin_end = getattr(detection, "thin_end", None)
        if offset is None or thin_end is None:
            return centre
        along = cam.backproject_to_plane(np.array(source.center) + 5.0 * np.asarray(thin_end), OBJECT_PLANE_Z)
        direction = (along - centre)[:2]
        norm = np.linalg.norm(direction)
        if norm < 1e-9:
            return centre
        return np.array([*(centre[:2] + offset * direction / norm), centre[2]])

    def trace_reply(self, frame: PlanningFrame, source: SceneObject, target: SceneObject, detection=None) -> str:
        if frame.camera is None or frame.ee_position is None:
            raise PlanRejected("the offline planner needs the camera calibration and the end-effector position")
        cam = frame.camera
        src = self.grasp_point(cam, source, detection)
        tgt = cam.backproject_to_plane(np.array(target.center), OBJECT_PLANE_Z)
        place_z = TARGET_TOP_Z.get(target.name, 0.01) + PLACE_CLEARANCE
        ee = np.asarray(frame.ee_position, dtype=float)
        path = [  # (xyz, tolerance factor, min_hold, skippable, gripper event, what it is)
            (ee, 1.5, 1, False, None, "start"),
            ((src[0], src[1], HOVER_Z), 1.0, 1, True, None, "hover"),
            ((src[0], src[1], GRASP_Z), 0.8, 2, False, "close", "grasp"),
            ((src[0], src[1], CARRY_Z), 1.2, 1, True, None, "lift"),
            ((tgt[0], tgt[1], CARRY_Z), 1.2, 1, True, None, "carry"),
            ((tgt[0], tgt[1], place_z), 1.0, 1, False, "open", "place"),
            ((tgt[0], tgt[1], CARRY_Z), 1.5, 1, False, None, "retreat"),
        ]
        points = np.array([p[0] for p in path], dtype=float)
        pixels, _ = cam.project(points)
        tol = self.tol_fraction * max(frame.image_size)
        waypoints = [
            {"uv": [round(float(u), 1), round(float(v), 1)], "tol_px": round(tol * f, 1), "min_hold": hold,
             "skippable": skip, "weight": 1.0, "gripper": grip, "height_m": round(float(xyz[2]), 3),
             "tol_m": TOL_M[what]}
            for (u, v), (xyz, f, hold, skip, grip, what) in zip(pixels, path, strict=True)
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

    def plan(self, frame: PlanningFrame, reference: bool = True) -> Plan:
        source, target, detection = self._objects(frame)
        trace = validate_trace(self.trace_reply(frame, source, target, detection), frame.image_size)
        meta = {"image_hash": image_sha256(frame.rgb)}
        ref = _reference(lambda: self.reference_reply(), {source.name, target.name}, meta) if reference else None
        return Plan(frame.instruction, (source, target), trace, ref, self.name, True, meta)


def _reference(reply, object_names: set[str], meta: dict) -> ReferencePlan | None:
    """The reference plan from `reply()`, or None with the reason in `meta["reference_error"]`: a bad reference
    never rejects a good trace (only the constraints verifier needs it, and it refuses to run without it)."""
    try:
        return validate_reference_plan(reply(), object_names)
    except PlanRejected as exc:
        meta["reference_error"] = exc.reason
        return None
    except VLMError as exc:  # the trace arrived; an endpoint failing on the second call does not undo it
        meta["reference_error"] = f"VLM endpoint failed: {exc}"
        return None


def box_center(box) -> tuple[float, float]:
    return ((box[0] + box[2]) / 2, (box[1] + box[3]) / 2)


@register_planner("openai")
class VLMPlanner:
    """A real VLM over an OpenAI-compatible endpoint, with the paper's two-call scheme (objects, then trace) and,
    for the constraints verifier, the paper's reference-plan prompt."""

    stand_in = False
    privileged = False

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

    def plan(self, frame: PlanningFrame, reference: bool = True) -> Plan:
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
        ref = None
        if reference and self.want_reference:

            def reply() -> str:
                return self.client.complete(prompts.CONSTRAINTS_PROMPT + context, frame.rgb, call="constraints",
                                            prompt_version=prompts.CONSTRAINTS_PROMPT_VERSION,
                                            instruction=frame.instruction, extra=context).text  # fmt: skip

            ref = _reference(reply, {o.name for o in scene}, meta)
        return Plan(frame.instruction, scene, trace, ref, self.name, False, meta)


def make_planner(config, cache_dir: str | Path | None = None) -> Planner:
    """The planner a `PlannerConfig` names."""
    if config.kind == "offline":
        return OfflinePlanner()
    if config.kind == "oracle":  # registered by planning/oracle.py, which the package imports
        return PLANNER_REGISTRY["oracle"]()
    if config.kind == "openai":
        client = ChatCompletionsClient(
            config.base_url, config.model, api_key_env=config.api_key_env, timeout_s=config.timeout_s,
            max_retries=config.max_retries, json_mode=config.json_mode,
            cache_dir=cache_dir if config.cache else None,
        )  # fmt: skip
        return VLMPlanner(client, extended_prompt=config.extended_prompt, detector=ColorDetector())
    raise ValueError(f"unknown planner kind {config.kind!r}; registered: {sorted(PLANNER_REGISTRY)}")
