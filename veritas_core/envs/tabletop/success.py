"""SimplerEnv's success rule and partial metrics, evaluated from privileged simulator state every step.

success (at a step): the source is over the target (xy within the target's half bbox diagonal + 3 mm), its bottom
rests within z_tolerance above the target's support surface, it is released (not held by both fingers) and at
rest; for carrot and cube it also touches nothing but the target and the robot. The episode's reported metric is
success at the final step; the first step it held is recorded too (V-GPS stops there).
Partial metrics as SimplerEnv logs them: moved_correct_obj, moved_wrong_obj, grasped, consecutive_grasp.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from veritas_core.envs.tabletop.scene import OBJECTS

if TYPE_CHECKING:
    from veritas_core.envs.base import Observation
    from veritas_core.envs.tabletop.env import TabletopEnv

XY_MARGIN = 0.003
MOVED = 0.03  # metres of xy displacement that count as "moved" (SimplerEnv)
CONSECUTIVE_GRASP_STEPS = 5
REST_SPEED = 0.1  # m/s: faster than this, the source is still falling or sliding


class SuccessTracker:
    # Set once from the model; everything else is episode history that an env snapshot must carry.
    STATIC = frozenset({"_data", "task", "_source_body", "_target_body", "_geom_body", "_allowed_touch", "_pads",
                        "_source_dof", "_object_bodies", "_source_spec", "_target_spec"})  # fmt: skip

    def __init__(self, env: TabletopEnv) -> None:
        m, d = env.model, env.data
        self._data = d
        self.task = env.task
        self._source_body = m.body(self.task.source).id
        self._target_body = m.body(self.task.target).id
        self._geom_body = m.geom_bodyid.copy()
        robot = {m.body(n).id for n in ("gripper", "finger_left", "finger_right")}
        self._allowed_touch = robot | {self._target_body}
        self._pads = (m.geom("pad_left").id, m.geom("pad_right").id)
        self._source_dof = m.jnt_dofadr[m.joint(f"{self.task.source}_free").id]
        self._object_bodies = {name: m.body(name).id for name in OBJECTS}
        self._start_xy = {name: d.xpos[b][:2].copy() for name, b in self._object_bodies.items()}
        self._source_spec = OBJECTS[self.task.source]
        self._target_spec = OBJECTS[self.task.target]
        self.first_success_step: int | None = None
        self.grasp_run = 0
        self.ever_consecutive_grasp = False
        self.ever_grasped = False

    def _source_contacts(self) -> tuple[set[int], set[int]]:
        """(bodies touching the source, pad geoms touching the source)."""
        d = self._data
        bodies: set[int] = set()
        pads: set[int] = set()
        for i in range(d.ncon):
            g1, g2 = d.contact.geom1[i], d.contact.geom2[i]
            b1, b2 = self._geom_body[g1], self._geom_body[g2]
            if b1 == self._source_body or b2 == self._source_body:
                other_geom, other_body = (g2, b2) if b1 == self._source_body else (g1, b1)
                bodies.add(int(other_body))
                if other_geom in self._pads:
                    pads.add(int(other_geom))
        return bodies, pads

    def measure(self) -> dict:
        """The success rule's quantities now, without touching the episode history (the oracle potential
        reads them on candidate futures)."""
        d = self._data
        src, tgt = d.xpos[self._source_body], d.xpos[self._target_body]
        touching, pads = self._source_contacts()
        grasped = len(pads) == 2
        xy_distance = float(np.linalg.norm(src[:2] - tgt[:2]))
        xy_ok = xy_distance <= self._target_spec.half_diagonal_xy + XY_MARGIN
        z_gap = float((src[2] - self._source_spec.rest_z) - (tgt[2] + self.task.support_z))
        z_ok = -0.01 <= z_gap <= self.task.z_tolerance
        speed = float(np.linalg.norm(d.qvel[self._source_dof : self._source_dof + 3]))
        resting = speed < REST_SPEED
        contact_ok = (not self.task.require_contact) or (
            self._target_body in touching and touching <= self._allowed_touch
        )
        moves = {
            name: float(np.linalg.norm(d.xpos[b][:2] - self._start_xy[name])) for name, b in self._object_bodies.items()
        }
        source_move = moves.pop(self.task.source)
        return {
            "success": bool(xy_ok and z_ok and not grasped and resting and contact_ok),
            "grasped": grasped,
            "pads_touching": len(pads),
            "xy_distance": xy_distance,
            "xy_ok": xy_ok,
            "z_gap": z_gap,
            "z_ok": z_ok,
            "resting": resting,
            "contact_ok": contact_ok,
            "source_move": source_move,
            "moves": moves,
        }

    def update(self, observation: Observation) -> dict:
        m = self.measure()
        grasped = m["grasped"]
        self.grasp_run = self.grasp_run + 1 if grasped else 0
        self.ever_grasped |= grasped
        self.ever_consecutive_grasp |= self.grasp_run >= CONSECUTIVE_GRASP_STEPS
        success = m["success"]
        if success and self.first_success_step is None:
            self.first_success_step = observation.t
        moves, source_move = m["moves"], m["source_move"]
        return {
            "success": success,
            "first_success_step": self.first_success_step,
            "grasped": grasped,
            "ever_grasped": self.ever_grasped,
            "consecutive_grasp": self.ever_consecutive_grasp,
            "moved_correct_obj": source_move > MOVED and all(v < source_move for v in moves.values()),
            "moved_wrong_obj": any(v > MOVED for v in moves.values()) and any(v > source_move for v in moves.values()),
            "source_target_xy": m["xy_distance"],
            "source_z_gap": m["z_gap"],
        }
