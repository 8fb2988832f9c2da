"""Prompts for trace planning. The paper's two prompts (Appendix A) are kept verbatim; everything else here is
ours and says so. Each has a version string that is part of the VLM reply cache key: edit a prompt, bump it.

The paper's two-call scheme: call 1 identifies the relevant objects, their roles and boxes; call 2 gets the same
image and instruction with those detections and returns the waypoints.
"""

from __future__ import annotations

import json

# Verbatim from the paper (Appendix A, "prompts used for visual trace generation for VERITAS"); the doubled braces
# are the paper's own (it is a Python format string there), so it is formatted with .format(instruction=...).
VERITAS_TRACE_PROMPT = (
    "Generate 5-10 absolute pixel waypoints (u,v) for the robot end-effector to \n"
    "complete the task.\n"
    "Return JSON matching schema:\n"
    'waypoints: [{{"uv": [u,v], "tol_px": float, "min_hold": int, \n'
    '"skippable": bool, "weight": float}}],\n'
    "confidence: float, notes: optional.\n"
    "Instruction: {instruction}.\n"
    "pixel coords are absolute."
)
VERITAS_TRACE_PROMPT_VERSION = "paper-v1"

# Verbatim from the paper (Appendix A, "prompts used ... for the VLM-Constraints verifier").
CONSTRAINTS_PROMPT = (
    "Generate a waypoint plan for a robot end effector.\n"
    "Use ONLY reference-based waypoints \n"
    "(ref strings): role:source, role:target, object:<name>, midpoint(refA,refB).\n"
    "\n"
    "DO NOT return any pixel coordinates. \n"
    "Return 5 to 10 waypoints, sequential, each with tol_norm and min_hold \n"
    "(frames to hold inside tolerance).\n"
    "The waypoints should guide approach, alignment, \n"
    "and placement using the referenced objects."
)
CONSTRAINTS_PROMPT_VERSION = "paper-v1"

# Ours (the paper describes this call but does not print its prompt).
OBJECTS_PROMPT = (
    "You see a robot workspace. Instruction: {instruction}.\n"
    "List the objects the task is about. Return JSON: "
    '{{"objects": [{{"name": str, "role": "source" | "target" | "other", "box": [u0, v0, u1, v1]}}]}}, '
    "where source is the object to move, target is where it goes, and boxes are absolute pixel bounds in this "
    "{width}x{height} image."
)
OBJECTS_PROMPT_VERSION = "veritas-v1"

# Ours: the paper's trace prompt plus the optional fields the gripper-, depth- and tolerance-aware options read.
VERITAS_TRACE_PROMPT_EXTENDED = VERITAS_TRACE_PROMPT + (
    '\nEach waypoint may also carry "gripper": "open" | "close" (the gripper event expected on reaching it), '
    '"height_m": float (end-effector height above the table, metres) and "tol_m": float (how close, in metres, '
    "the end effector must come: tight where it grasps or places, loose in transit)."
)
VERITAS_TRACE_PROMPT_EXTENDED_VERSION = "veritas-ext-v2"


def detections_context(objects: list[dict]) -> str:
    """The call-2 hint: the detections from call 1, as JSON appended to the trace prompt."""
    return "\nDetected objects (absolute pixels): " + json.dumps(objects, separators=(",", ":"))


def trace_prompt(instruction: str, *, extended: bool = False) -> tuple[str, str]:
    """(prompt text, version) of the VERITAS trace prompt for an instruction."""
    instruction = instruction if instruction else "No instruction provided"
    if extended:
        return VERITAS_TRACE_PROMPT_EXTENDED.format(instruction=instruction), VERITAS_TRACE_PROMPT_EXTENDED_VERSION
    return VERITAS_TRACE_PROMPT.format(instruction=instruction), VERITAS_TRACE_PROMPT_VERSION
