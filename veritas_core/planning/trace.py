"""What a planner (a VLM, or the offline stand-in) returns: the paper's plan formats, as plain validated types.

- `WaypointTrace`: the VERITAS verifier's absolute-pixel trace, the paper's JSON schema
  {waypoints: [{uv, tol_px, min_hold, skippable, weight}], confidence, notes}, plus two optional fields per
  waypoint beyond it: `gripper` ("open" / "close", the event expected on reaching the waypoint) and `height_m`
  (estimated end-effector height above the table), for gripper- and depth-aware scoring, and `tol_m` (the
  tolerance in metres, for scoring with metric tolerances).
- `ReferencePlan`: the VLM-constraints verifier's object-centric plan: waypoints given as references
  (role:source, role:target, object:<name>, midpoint(refA,refB)) with tol_norm and min_hold.
- `SceneObject`: the objects the task is about, with a role and a detection box.
All are frozen dataclasses with `to_dict` / `from_dict` so plans travel as JSON (logs, caches, MCAP).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Literal

import numpy as np

MIN_WAYPOINTS, MAX_WAYPOINTS = 5, 10  # the paper's clamp (Algorithm "VERITAS Verifier", line 2)
GripperEvent = Literal["open", "close"]


class PlanRejected(ValueError):
    """A planner reply that cannot be turned into a valid plan. `reason` says why, for logs and the CLI."""

    def __init__(self, reason: str, reply: str | None = None) -> None:
        super().__init__(reason)
        self.reason = reason
        self.reply = reply


@dataclass(frozen=True)
class Waypoint:
    uv: tuple[float, float]
    tol_px: float
    min_hold: int = 1
    skippable: bool = False
    weight: float = 1.0
    gripper: GripperEvent | None = None
    height_m: float | None = None
    tol_m: float | None = None  # tolerance in metres at the waypoint (tight at grasp and place, loose in transit)


@dataclass(frozen=True)
class WaypointTrace:
    waypoints: tuple[Waypoint, ...]
    confidence: float = 1.0
    notes: str | None = None
    repairs: tuple[str, ...] = ()  # what validation changed, in words (empty for a clean reply)

    @property
    def uv(self) -> np.ndarray:
        """(K, 2) waypoint pixels."""
        return np.array([w.uv for w in self.waypoints], dtype=np.float64)

    @property
    def tol_px(self) -> np.ndarray:
        return np.array([w.tol_px for w in self.waypoints], dtype=np.float64)

    def to_dict(self) -> dict:
        return {"waypoints": [asdict(w) | {"uv": list(w.uv)} for w in self.waypoints], "confidence": self.confidence,
                "notes": self.notes, "repairs": list(self.repairs)}  # fmt: skip

    @classmethod
    def from_dict(cls, payload: dict) -> WaypointTrace:
        points = tuple(Waypoint(**(w | {"uv": tuple(w["uv"])})) for w in payload["waypoints"])
        return cls(points, payload.get("confidence", 1.0), payload.get("notes"), tuple(payload.get("repairs", ())))


@dataclass(frozen=True)
class RefWaypoint:
    ref: str  # role:source | role:target | object:<name> | midpoint(refA,refB)
    tol_norm: float
    min_hold: int = 1
    skippable: bool = False


@dataclass(frozen=True)
class SceneObject:
    name: str
    role: str  # "source", "target" or "other"
    box: tuple[float, float, float, float]  # u0, v0, u1, v1 pixels
    center: tuple[float, float]

    @property
    def scale_px(self) -> float:
        """Half the box diagonal: the object-scale normaliser of the constraints verifier."""
        u0, v0, u1, v1 = self.box
        return max(0.5 * float(np.hypot(u1 - u0, v1 - v0)), 1.0)


@dataclass(frozen=True)
class ReferencePlan:
    waypoints: tuple[RefWaypoint, ...]
    repairs: tuple[str, ...] = ()

    def to_dict(self) -> dict:
        return {"waypoints": [asdict(w) for w in self.waypoints], "repairs": list(self.repairs)}

    @classmethod
    def from_dict(cls, payload: dict) -> ReferencePlan:
        return cls(tuple(RefWaypoint(**w) for w in payload["waypoints"]), tuple(payload.get("repairs", ())))


@dataclass(frozen=True)
class Plan:
    """One episode's plan: what the verifiers need, from one planner call (two VLM requests)."""

    instruction: str
    objects: tuple[SceneObject, ...]
    trace: WaypointTrace
    reference: ReferencePlan | None = None
    planner: str = ""
    stand_in: bool = False  # True for the offline planner: it stands in for a VLM
    meta: dict = field(default_factory=dict)

    def object(self, role_or_name: str) -> SceneObject | None:
        for o in self.objects:
            if role_or_name in (o.role, o.name):
                return o
        return None

    def to_dict(self) -> dict:
        return {
            "instruction": self.instruction, "planner": self.planner, "stand_in": self.stand_in,
            "objects": [asdict(o) | {"box": list(o.box), "center": list(o.center)} for o in self.objects],
            "trace": self.trace.to_dict(), "reference": self.reference.to_dict() if self.reference else None,
            "meta": self.meta,
        }  # fmt: skip

    @classmethod
    def from_dict(cls, payload: dict) -> Plan:
        objects = tuple(
            SceneObject(o["name"], o["role"], tuple(o["box"]), tuple(o["center"])) for o in payload["objects"]
        )
        reference = ReferencePlan.from_dict(payload["reference"]) if payload.get("reference") else None
        return cls(payload["instruction"], objects, WaypointTrace.from_dict(payload["trace"]), reference,
                   payload.get("planner", ""), payload.get("stand_in", False), payload.get("meta", {}))  # fmt: skip
