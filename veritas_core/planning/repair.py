"""Validation and repair of planner replies, as the paper states it (clamp to 5-10 waypoints, start and end
non-skippable) plus what a real VLM gets wrong: prose or code fences around the JSON, Python literals, trailing
commas, numbers as strings, other key spellings, coordinates normalised to [0, 1], points slightly off the image,
non-positive tolerances. Every change is recorded in the result's `repairs`; a reply that cannot be repaired
safely raises `PlanRejected` with the reason. No input makes these functions raise anything else.
"""

from __future__ import annotations

import itertools
import json
import math
import re
from dataclasses import replace
from typing import Any

from veritas_core.planning.trace import (
    MAX_WAYPOINTS,
    MIN_WAYPOINTS,
    PlanRejected,
    ReferencePlan,
    RefWaypoint,
    Waypoint,
    WaypointTrace,
)

OFF_IMAGE_MARGIN = 0.10  # points up to 10% of the image size outside it are clamped in; further out, dropped
DEFAULT_TOL_FRACTION = 0.06  # tol_px when a reply gives none: 6% of the image side (about 8 px at 128 px)
MIN_TOL_PX = 1.0
GRIPPER_WORDS = {"open": "open", "opened": "open", "release": "open", "ungrasp": "open",
                 "close": "close", "closed": "close", "grasp": "close", "grip": "close"}  # fmt: skip
_FENCE = re.compile(r"```(?:json|JSON)?\s*(.*?)```", re.DOTALL)
_TRAILING_COMMA = re.compile(r",\s*([}\]])")


# --- JSON extraction ----------------------------------------------------------------------------------------------


def _balanced_spans(text: str) -> list[str]:
    """Top-level {...} and [...] spans of `text`, outermost first, ignoring brackets inside strings."""
    spans, stack, start, in_string, escape = [], [], 0, False, False
    for i, ch in enumerate(text):
        if in_string:
            if escape:
                escape = False
            elif ch == "\\":
                escape = True
            elif ch == '"':
                in_string = False
            continue
        if ch == '"':
            in_string = True
        elif ch in "{[":
            if not stack:
                start = i
            stack.append("}" if ch == "{" else "]")
        elif ch in "}]":
            if stack and stack[-1] == ch:
                stack.pop()
                if not stack:
                    spans.append(text[start : i + 1])
            else:
                stack.clear()
    return spans


def _loads_lenient(candidate: str, repairs: list[str]) -> Any:
    try:
        return json.loads(candidate)
    except (json.JSONDecodeError, RecursionError):
        pass
    fixed = _TRAILING_COMMA.sub(r"\1", candidate)
    fixed = re.sub(r"\bTrue\b", "true", fixed)
    fixed = re.sub(r"\bFalse\b", "false", fixed)
    fixed = re.sub(r"\bNone\b", "null", fixed)
    if '"' not in fixed:
        fixed = fixed.replace("'", '"')  # a Python-style dict with single quotes and no double quotes at all
    try:
        value = json.loads(fixed)
    except (json.JSONDecodeError, RecursionError):
        return None
    repairs.append("fixed JSON syntax (trailing commas, Python literals or single quotes)")
    return value


def extract_json(reply: Any, repairs: list[str]) -> Any:
    """The JSON value in a reply: the whole text, else a fenced block, else the first balanced {...} / [...]."""
    if isinstance(reply, (dict, list)):
        return reply
    if not isinstance(reply, str):
        raise PlanRejected(f"reply is a {type(reply).__name__}, not text")
    text = reply.strip()
    if not text:
        raise PlanRejected("reply is empty")
    try:
        return json.loads(text)
    except (json.JSONDecodeError, RecursionError):
        pass
    candidates = []
    fenced = _FENCE.findall(text)
    if fenced:
        candidates += [f.strip() for f in fenced]
    candidates += _balanced_spans(text)
    for i, candidate in enumerate(candidates):
        value = _loads_lenient(candidate, repairs)
        if value is not None:
            repairs.append("took the JSON out of a code fence" if i < len(fenced) else "took the JSON out of prose")
            return value
    raise PlanRejected("reply holds no parseable JSON object", reply[:500])


# --- field coercion -------------------------------------------------------------------------------------------------


def _number(value: Any) -> float | None:
    if isinstance(value, bool):
        return None
    if isinstance(value, (int, float)):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, str):
        try:
            number = float(value.strip().rstrip("px").strip())
        except ValueError:
            return None
        return number if math.isfinite(number) else None
    return None


def _boolean(value: Any) -> bool | None:
    if isinstance(value, bool):
        return value
    if isinstance(value, (int, float)) and value in (0, 1):
        return bool(value)
    if isinstance(value, str) and value.strip().lower() in ("true", "false", "yes", "no", "0", "1"):
        return value.strip().lower() in ("true", "yes", "1")
    return None


def _point(raw: dict) -> tuple[float, float] | None:
    value = None
    for key in ("uv", "point", "pixel", "xy", "coords", "position"):
        if key in raw:
            value = raw[key]
            break
    if value is None and "u" in raw and "v" in raw:
        value = [raw["u"], raw["v"]]
    if value is None and "x" in raw and "y" in raw:
        value = [raw["x"], raw["y"]]
    if isinstance(value, str):
        value = re.findall(r"-?\d+(?:\.\d+)?(?:[eE]-?\d+)?", value)
    if isinstance(value, dict):
        value = [value.get("u", value.get("x")), value.get("v", value.get("y"))]
    if not isinstance(value, (list, tuple)) or len(value) != 2:
        return None
    u, v = _number(value[0]), _number(value[1])
    return None if u is None or v is None else (u, v)


def _waypoint_list(payload: Any, repairs: list[str]) -> list:
    if isinstance(payload, list):
        repairs.append("reply was a bare list: read it as the waypoints")
        return payload
    if not isinstance(payload, dict):
        raise PlanRejected(f"reply JSON is a {type(payload).__name__}, not an object with waypoints")
    for key in ("waypoints", "trace", "points", "path"):
        if key in payload:
            if key != "waypoints":
                repairs.append(f"read waypoints from {key!r}")
            value = payload[key]
            if isinstance(value, list):
                return value
            raise PlanRejected(f"{key!r} is a {type(value).__name__}, not a list")
    raise PlanRejected(f"reply has no waypoints (keys: {sorted(map(str, payload))[:10]})")


def _resample(items: list, count: int) -> list:
    """`count` items evenly spaced over `items`, keeping the first and the last."""
    if count >= len(items):
        return items
    idx = [round(i * (len(items) - 1) / (count - 1)) for i in range(count)]
    return [items[i] for i in idx]


def _densify(points: list[Waypoint], count: int) -> list[Waypoint]:
    """Insert midpoints in the longest segments until there are `count` waypoints."""
    points = list(points)
    while len(points) < count:
        lengths = [math.dist(a.uv, b.uv) for a, b in itertools.pairwise(points)]
        k = max(range(len(lengths)), key=lengths.__getitem__)
        a, b = points[k], points[k + 1]
        mid = Waypoint(uv=((a.uv[0] + b.uv[0]) / 2, (a.uv[1] + b.uv[1]) / 2), tol_px=(a.tol_px + b.tol_px) / 2,
                       min_hold=1, skippable=True, weight=min(a.weight, b.weight))  # fmt: skip
        points.insert(k + 1, mid)
    return points


# --- traces -------------------------------------------------------------------------------------------------------


def validate_trace(reply: Any, image_size: tuple[int, int]) -> WaypointTrace:
    """A `WaypointTrace` from a VLM reply (text or parsed JSON) for an image of (width, height) pixels."""
    try:
        return _validate_trace(reply, image_size)
    except PlanRejected:
        raise
    except Exception as exc:  # the contract: typed rejection, never a crash
        raise PlanRejected(f"unreadable trace reply: {type(exc).__name__}: {exc}") from exc


def _validate_trace(reply: Any, image_size: tuple[int, int]) -> WaypointTrace:
    width, height = image_size
    repairs: list[str] = []
    payload = extract_json(reply, repairs)
    raw_points = _waypoint_list(payload, repairs)
    parsed: list[tuple[dict, tuple[float, float]]] = []
    for k, raw in enumerate(raw_points):
        if isinstance(raw, (list, tuple)) and len(raw) == 2:
            raw = {"uv": raw}
            repairs.append(f"waypoint {k}: a bare [u, v] pair")
        if not isinstance(raw, dict):
            repairs.append(f"dropped waypoint {k}: not an object")
            continue
        point = _point(raw)
        if point is None:
            repairs.append(f"dropped waypoint {k}: no finite (u, v)")
            continue
        parsed.append((raw, point))
    if len(parsed) < 2:
        raise PlanRejected(f"only {len(parsed)} usable waypoint(s); a trace needs at least 2")

    if all(0.0 <= c <= 1.0 for _, p in parsed for c in p) and max(width, height) > 2:
        parsed = [(raw, (p[0] * width, p[1] * height)) for raw, p in parsed]
        repairs.append("coordinates were normalised to [0, 1]: scaled to pixels")

    default_tol = DEFAULT_TOL_FRACTION * max(width, height)
    points: list[Waypoint] = []
    for k, (raw, (u, v)) in enumerate(parsed):
        mu, mv = OFF_IMAGE_MARGIN * width, OFF_IMAGE_MARGIN * height
        if not (-mu <= u <= width - 1 + mu and -mv <= v <= height - 1 + mv):
            repairs.append(f"dropped waypoint {k}: ({u:.0f}, {v:.0f}) is outside the {width}x{height} image")
            continue
        if not (0 <= u <= width - 1 and 0 <= v <= height - 1):
            u, v = min(max(u, 0.0), width - 1.0), min(max(v, 0.0), height - 1.0)
            repairs.append(f"waypoint {k}: clamped into the image")
        tol = _number(raw.get("tol_px", raw.get("tol", raw.get("tolerance"))))
        if tol is None:
            tol = default_tol
            repairs.append(f"waypoint {k}: no tol_px, used {default_tol:.1f}")
        elif tol < MIN_TOL_PX:
            repairs.append(f"waypoint {k}: tol_px {tol:g} raised to {MIN_TOL_PX:g}")
            tol = MIN_TOL_PX
        hold = _number(raw.get("min_hold", 1))
        if hold is None or hold < 1:
            repairs.append(f"waypoint {k}: min_hold {raw.get('min_hold')!r} -> 1")
            hold = 1
        elif hold != int(hold):
            repairs.append(f"waypoint {k}: min_hold {hold:g} rounded")
        skippable = _boolean(raw.get("skippable", False))
        if skippable is None:
            repairs.append(f"waypoint {k}: skippable {raw.get('skippable')!r} read as false")
            skippable = False
        weight = _number(raw.get("weight", 1.0))
        if weight is None or weight <= 0:
            repairs.append(f"waypoint {k}: weight {raw.get('weight')!r} -> 1")
            weight = 1.0
        gripper = None
        if raw.get("gripper") is not None:
            gripper = GRIPPER_WORDS.get(str(raw["gripper"]).strip().lower())
            if gripper is None:
                repairs.append(f"waypoint {k}: gripper {raw['gripper']!r} is not open/close: ignored")
        height_m = _number(raw["height_m"]) if raw.get("height_m") is not None else None
        if height_m is not None and height_m < 0:
            repairs.append(f"waypoint {k}: height_m {height_m:g} -> 0")
            height_m = 0.0
        tol_m = _number(raw["tol_m"]) if raw.get("tol_m") is not None else None
        if tol_m is not None and tol_m <= 0:
            repairs.append(f"waypoint {k}: tol_m {tol_m:g} is not positive: ignored")
            tol_m = None
        points.append(Waypoint((float(u), float(v)), float(tol), round(hold), skippable, float(weight),
                               gripper, height_m, tol_m))  # fmt: skip
    if len(points) < 2:
        raise PlanRejected(f"only {len(points)} waypoint(s) left inside the image; a trace needs at least 2")
    if len(points) > MAX_WAYPOINTS:
        repairs.append(f"{len(points)} waypoints resampled to {MAX_WAYPOINTS}")
        points = _resample(points, MAX_WAYPOINTS)
    if len(points) < MIN_WAYPOINTS:
        repairs.append(f"{len(points)} waypoints densified to {MIN_WAYPOINTS} with midpoints")
        points = _densify(points, MIN_WAYPOINTS)
    for end in (0, len(points) - 1):
        if points[end].skippable:
            repairs.append(f"waypoint {end} ({'start' if end == 0 else 'end'}) made non-skippable")
            w = points[end]
            points[end] = replace(w, skippable=False)

    confidence, notes = None, None
    if isinstance(payload, dict):
        confidence = _number(payload.get("confidence"))
        if confidence is not None and not 0 <= confidence <= 1:
            repairs.append(f"confidence {confidence:g} clamped to [0, 1]")
            confidence = min(max(confidence, 0.0), 1.0)
        notes = payload.get("notes")
        notes = None if notes is None else str(notes)[:2000]
    if confidence is None:
        repairs.append("no confidence given: recorded as 0.5")
        confidence = 0.5
    return WaypointTrace(tuple(points), float(confidence), notes, tuple(repairs))


# --- reference plans ----------------------------------------------------------------------------------------------

_REF = re.compile(r"^\s*(role:(source|target)|object:[A-Za-z0-9_ -]+|midpoint\((.+)\))\s*$")


def _split_args(inner: str) -> list[str] | None:
    depth, start, parts = 0, 0, []
    for i, ch in enumerate(inner):
        if ch == "(":
            depth += 1
        elif ch == ")":
            depth -= 1
            if depth < 0:
                return None
        elif ch == "," and depth == 0:
            parts.append(inner[start:i])
            start = i + 1
    parts.append(inner[start:])
    return parts if depth == 0 else None


def check_reference(ref: str, object_names: set[str] | None = None, depth: int = 0) -> str | None:
    """None if `ref` is well-formed (and names known objects), else the reason it is not."""
    if depth > 4:
        return "midpoints nested too deep"
    m = _REF.match(ref)
    if not m:
        return f"{ref!r} is not role:source, role:target, object:<name> or midpoint(a,b)"
    if ref.strip().startswith("object:") and object_names is not None:
        name = ref.strip()[len("object:") :].strip()
        if name not in object_names:
            return f"{ref!r} names an object not in the plan's objects ({sorted(object_names)})"
    if m.group(3) is not None:
        parts = _split_args(m.group(3))
        if parts is None or len(parts) != 2:
            return f"{ref!r}: midpoint takes two references"
        for part in parts:
            reason = check_reference(part, object_names, depth + 1)
            if reason:
                return reason
    return None


def validate_reference_plan(reply: Any, object_names: set[str] | None = None) -> ReferencePlan:
    try:
        return _validate_reference_plan(reply, object_names)
    except PlanRejected:
        raise
    except Exception as exc:
        raise PlanRejected(f"unreadable reference plan: {type(exc).__name__}: {exc}") from exc


def _validate_reference_plan(reply: Any, object_names: set[str] | None) -> ReferencePlan:
    repairs: list[str] = []
    raw_points = _waypoint_list(extract_json(reply, repairs), repairs)
    points: list[RefWaypoint] = []
    for k, raw in enumerate(raw_points):
        if isinstance(raw, str):
            raw = {"ref": raw}
            repairs.append(f"waypoint {k}: a bare reference string")
        if not isinstance(raw, dict):
            repairs.append(f"dropped waypoint {k}: not an object")
            continue
        ref = raw.get("ref", raw.get("reference"))
        if not isinstance(ref, str):
            why = "pixel coordinates instead of a reference" if _point(raw) else "no ref string"
            repairs.append(f"dropped waypoint {k}: {why}")
            continue
        ref = re.sub(r"\s+", "", ref) if ref.strip().startswith("midpoint") else ref.strip()
        reason = check_reference(ref, object_names)
        if reason:
            repairs.append(f"dropped waypoint {k}: {reason}")
            continue
        tol = _number(raw.get("tol_norm", raw.get("tol")))
        if tol is None or tol <= 0:
            repairs.append(f"waypoint {k}: tol_norm {raw.get('tol_norm')!r} -> 1.0")
            tol = 1.0
        hold = _number(raw.get("min_hold", 1))
        if hold is None or hold < 1:
            hold = 1
            repairs.append(f"waypoint {k}: min_hold -> 1")
        skippable = _boolean(raw.get("skippable", False))
        points.append(RefWaypoint(ref, float(tol), round(hold), bool(skippable)))
    if len(points) < 2:
        raise PlanRejected(f"only {len(points)} usable reference waypoint(s); a plan needs at least 2")
    if len(points) > MAX_WAYPOINTS:
        repairs.append(f"{len(points)} waypoints resampled to {MAX_WAYPOINTS}")
        points = _resample(points, MAX_WAYPOINTS)
    if len(points) < MIN_WAYPOINTS:
        # References cannot be interpolated safely; a short plan is kept and said so.
        repairs.append(f"only {len(points)} reference waypoints (the paper asks for 5-10): kept as given")
    for end in (0, len(points) - 1):
        if points[end].skippable:
            w = points[end]
            points[end] = RefWaypoint(w.ref, w.tol_norm, w.min_hold, False)
            repairs.append(f"waypoint {end} made non-skippable")
    return ReferencePlan(tuple(points), tuple(repairs))


# --- object lists (the first VLM call) ----------------------------------------------------------------------------


def validate_objects(reply: Any, image_size: tuple[int, int]) -> list[dict]:
    """[{name, role, box (or None)}] from the objects call; exactly one source and one target are required."""
    try:
        return _validate_objects(reply, image_size)
    except PlanRejected:
        raise
    except Exception as exc:
        raise PlanRejected(f"unreadable object list: {type(exc).__name__}: {exc}") from exc


def _validate_objects(reply: Any, image_size: tuple[int, int]) -> list[dict]:
    width, height = image_size
    repairs: list[str] = []
    payload = extract_json(reply, repairs)
    items = payload.get("objects") if isinstance(payload, dict) else payload
    if not isinstance(items, list):
        raise PlanRejected("object reply has no 'objects' list")
    objects = []
    for raw in items:
        if not isinstance(raw, dict) or not isinstance(raw.get("name"), str) or not raw["name"].strip():
            continue
        role = str(raw.get("role", "other")).strip().lower()
        role = role if role in ("source", "target") else "other"
        box = raw.get("box", raw.get("bbox"))
        numbers = [_number(b) for b in box] if isinstance(box, (list, tuple)) and len(box) == 4 else None
        if numbers is None or any(n is None for n in numbers):
            numbers = None
        else:
            u0, v0, u1, v1 = numbers
            u0, u1 = sorted((min(max(u0, 0), width - 1), min(max(u1, 0), width - 1)))
            v0, v1 = sorted((min(max(v0, 0), height - 1), min(max(v1, 0), height - 1)))
            numbers = [u0, v0, u1, v1]
        objects.append({"name": raw["name"].strip().lower().replace(" ", "_"), "role": role, "box": numbers})
    for role in ("source", "target"):
        count = sum(o["role"] == role for o in objects)
        if count != 1:
            raise PlanRejected(f"object reply names {count} {role} object(s); exactly one is needed")
    return objects
