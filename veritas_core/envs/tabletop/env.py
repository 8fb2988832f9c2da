"""The MuJoCo tabletop environment: one task of the suite, driven by Bridge-layout end-effector deltas.

Control: each action moves the mocap target of the welded gripper by its (clipped) deltas; the target is swept
linearly over the control period in INTERPOLATION_STAGES so the gripper moves smoothly instead of jumping, and the
finger position actuators are commanded to the gripper value. The episode always runs to the task's step limit
(SimplerEnv records success at the final step) unless physics becomes unstable or an object leaves the table.
"""

from __future__ import annotations

import copy
import threading
import time
from dataclasses import dataclass

import mujoco
import numpy as np

from veritas_core.envs.base import (
    ACTION_NAMES,
    EpisodeOverError,
    Observation,
    StepResult,
    validate_action,
)
from veritas_core.envs.camera import PinholeCamera
from veritas_core.envs.tabletop.corpus import task_spec
from veritas_core.envs.tabletop.layouts import Layout, fixed_layout, random_layout
from veritas_core.envs.tabletop.scene import (
    CAMERA_NAME,
    FINGER_MAX,
    OBJECTS,
    TCP_TO_TIP,
    TIMESTEP_S,
    scene_xml,
)
from veritas_core.envs.tabletop.success import SuccessTracker

MAX_TRANSLATION = 0.05  # metres per control step (Bridge deltas are mostly under 3 cm at 5 Hz)
MAX_ROTATION = 0.25  # radians per control step
MAX_TILT = 0.6  # roll and pitch stay within this of pointing straight down
TCP_BOUNDS = np.array([[0.05, -0.45, TCP_TO_TIP + 0.003], [0.80, 0.45, 0.35]])  # the tips never dig into the table
HOME_TCP = np.array([0.30, 0.0, 0.16])
# One GL call at a time per process: rollouts of several tasks run in threads of one process (Prefect's thread
# task runner), and EGL rendering from several threads at once crashed it (a segfault inside mjr_render, seen
# in CI). A frame here is a few milliseconds, so the wait is short; processes (rollout workers) are unaffected.
_GL_LOCK = threading.Lock()
INTERPOLATION_STAGES = 10
SETTLE_STEPS = 100  # physics steps at reset so objects come to rest before t = 0
# Beyond these the simulation has blown up (a flung object is caught by LOST_BELOW_Z instead).
MAX_LINEAR_SPEED = 10.0  # m/s
MAX_ANGULAR_SPEED = 200.0  # rad/s
LOST_BELOW_Z = -0.05  # an object this far below the table top has fallen off (or was flung)


@dataclass(frozen=True)
class SimSnapshot:
    """Everything that decides what the next steps do: MuJoCo's integration state (qpos, qvel, actuator and
    warm-start state, controls, mocap targets) and the env's own bookkeeping (the commanded target pose, the step
    counter, the success tracker's history). Privileged: for the oracle references (lookahead, expert trace)
    that replay candidates in a shadow copy of the same task; a policy or a deployable verifier never sees it."""

    task: str
    physics: np.ndarray
    target_pos: np.ndarray
    target_rpy: np.ndarray
    t: int
    done: bool
    layout: object
    tracker: dict


def quat_from_rpy(rpy: np.ndarray) -> np.ndarray:
    """wxyz quaternion of R = Rz(yaw) Ry(pitch) Rx(roll)."""
    r, p, y = np.asarray(rpy, float) / 2
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return np.array(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ]
    )


def rpy_from_matrix(m: np.ndarray) -> np.ndarray:
    """Inverse of quat_from_rpy for a rotation matrix (ZYX Euler angles)."""
    pitch = np.arcsin(np.clip(-m[2, 0], -1.0, 1.0))
    return np.array([np.arctan2(m[2, 1], m[2, 2]), pitch, np.arctan2(m[1, 0], m[0, 0])])


def wrap_angle(a: float) -> float:
    return float((a + np.pi) % (2 * np.pi) - np.pi)


def clip_action(action: np.ndarray) -> list[str]:
    """Clip in place to the per-step limits; returns the names of the dimensions that were out of range."""
    limits = np.array([MAX_TRANSLATION] * 3 + [MAX_ROTATION] * 3)
    low, high = np.concatenate([-limits, [0.0]]), np.concatenate([limits, [1.0]])
    out = (action < low) | (action > high)
    np.clip(action, low, high, out=action)
    return [ACTION_NAMES[i] for i in np.flatnonzero(out)]


class TabletopEnv:
    """One task of the embedded suite. Create it inside the process that uses it (renderers do not survive fork)."""

    def __init__(
        self,
        task: str,
        *,
        image_size: int = 128,
        render: bool = True,
        depth: bool = False,
        control_hz: float = 5.0,
    ) -> None:
        self.task = task_spec(task)  # an evaluation task or a pretraining-corpus pair
        self.instruction = self.task.instruction
        self.max_steps = self.task.max_steps
        self.image_size = image_size
        self.render_rgb = render
        self.render_depth = depth
        substeps = round(1.0 / (control_hz * TIMESTEP_S))
        if substeps % INTERPOLATION_STAGES:
            raise ValueError(f"control_hz={control_hz} gives {substeps} physics steps, not a multiple of 10")
        self._stage_steps = substeps // INTERPOLATION_STAGES

        self.model = mujoco.MjModel.from_xml_string(scene_xml(image_size))
        self.data = mujoco.MjData(self.model)
        m = self.model
        self._mocap = m.body_mocapid[m.body("ee_mocap").id]
        self._marker = m.body_mocapid[m.body("marker").id]
        self._tcp = m.site("tcp").id
        self._gripper_body = m.body("gripper").id
        self._gripper_qpos = m.jnt_qposadr[m.joint("gripper_free").id]
        self._gripper_dof = m.jnt_dofadr[m.joint("gripper_free").id]
        self._finger_qpos = [m.jnt_qposadr[m.joint(n).id] for n in ("finger_left", "finger_right")]
        self._finger_act = [m.actuator(n).id for n in ("finger_left", "finger_right")]
        self._object_body = {name: m.body(name).id for name in OBJECTS}
        joint_type = m.jnt_type[m.dof_jntid]
        dof_in_joint = np.arange(m.nv) - m.jnt_dofadr[m.dof_jntid]
        free, slide = mujoco.mjtJoint.mjJNT_FREE, mujoco.mjtJoint.mjJNT_SLIDE
        self._linear_dof = (joint_type == slide) | ((joint_type == free) & (dof_in_joint < 3))
        self._object_qpos = {name: m.jnt_qposadr[m.joint(f"{name}_free").id] for name in OBJECTS}
        self.last_render_seconds = 0.0
        self._renderer: mujoco.Renderer | None = None
        self._depth_renderer: mujoco.Renderer | None = None

        mujoco.mj_forward(m, self.data)
        cam = m.camera(CAMERA_NAME).id
        self.camera = PinholeCamera(
            image_size,
            image_size,
            float(m.cam_fovy[cam]),
            self.data.cam_xpos[cam].copy(),
            self.data.cam_xmat[cam].reshape(3, 3).copy(),
        )
        self._target_pos = HOME_TCP.copy()
        self._target_rpy = np.zeros(3)
        self._t = 0
        self._done = True
        self.layout: Layout | None = None
        self.success: SuccessTracker | None = None

    # --- episode -------------------------------------------------------------------------------------------

    def reset(self, *, layout: int | None = None, seed: int | None = None) -> Observation:
        if (layout is None) == (seed is None):
            raise ValueError("reset() takes exactly one of layout= (a fixed configuration) or seed= (random)")
        self.layout = (
            fixed_layout(self.task.name, layout) if layout is not None else random_layout(self.task.name, seed)
        )
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        for name, (x, y, yaw) in self.layout.poses.items():
            adr = self._object_qpos[name]
            d.qpos[adr : adr + 3] = (x, y, OBJECTS[name].rest_z + 0.001)
            d.qpos[adr + 3 : adr + 7] = quat_from_rpy(np.array([0.0, 0.0, yaw]))
        self._target_pos = HOME_TCP.copy()
        self._target_rpy = np.zeros(3)
        d.qpos[self._gripper_qpos : self._gripper_qpos + 3] = HOME_TCP
        d.qpos[self._gripper_qpos + 3 : self._gripper_qpos + 7] = (1, 0, 0, 0)
        d.mocap_pos[self._mocap] = HOME_TCP
        d.mocap_quat[self._mocap] = (1, 0, 0, 0)
        for q, a in zip(self._finger_qpos, self._finger_act, strict=True):
            d.qpos[q] = FINGER_MAX
            d.ctrl[a] = FINGER_MAX
        mujoco.mj_step(m, d, nstep=SETTLE_STEPS)
        self._t = 0
        self._done = False
        self._warnings = self._warning_counts()
        self.success = SuccessTracker(self)
        return self.observe()

    def step(self, action: np.ndarray) -> StepResult:
        if self._done:
            raise EpisodeOverError("the episode is over: call reset() first")
        action = validate_action(action)  # raises before any physics on NaN, inf or a wrong shape
        clipped = clip_action(action)
        info: dict = {"clipped": bool(clipped), "clipped_dims": clipped}

        m, d = self.model, self.data
        start_pos, start_rpy = self._target_pos.copy(), self._target_rpy.copy()
        goal_pos = start_pos + action[:3]
        bounded = np.clip(goal_pos, TCP_BOUNDS[0], TCP_BOUNDS[1])
        info["workspace_limited"] = bool(np.any(bounded != goal_pos))
        goal_rpy = start_rpy + action[3:6]
        goal_rpy[:2] = np.clip(goal_rpy[:2], -MAX_TILT, MAX_TILT)
        for a in self._finger_act:
            d.ctrl[a] = action[6] * FINGER_MAX
        for stage in range(1, INTERPOLATION_STAGES + 1):
            fraction = stage / INTERPOLATION_STAGES
            d.mocap_pos[self._mocap] = start_pos + (bounded - start_pos) * fraction
            d.mocap_quat[self._mocap] = quat_from_rpy(start_rpy + (goal_rpy - start_rpy) * fraction)
            mujoco.mj_step(m, d, nstep=self._stage_steps)
        self._target_pos = bounded
        self._target_rpy = np.array([goal_rpy[0], goal_rpy[1], wrap_angle(goal_rpy[2])])
        self._t += 1

        failure = self._failure()
        observation = self.observe()
        metrics = self.success.update(observation)
        info.update(metrics)
        terminated = failure is not None
        truncated = not terminated and self._t >= self.max_steps
        if terminated:
            info["failure_reason"] = failure
            info["success"] = False
        self._done = terminated or truncated
        return StepResult(observation, terminated, truncated, info)

    # --- privileged snapshots (oracle references only) -----------------------------------------------------------

    def snapshot(self) -> SimSnapshot:
        """The complete simulator state now (see SimSnapshot): `restore` on any env of the same task continues
        exactly as this one would."""
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        physics = np.empty(mujoco.mj_stateSize(self.model, spec))
        mujoco.mj_getState(self.model, self.data, physics, spec)
        tracker = {k: copy.deepcopy(v) for k, v in vars(self.success).items() if k not in SuccessTracker.STATIC}
        return SimSnapshot(self.task.name, physics, self._target_pos.copy(), self._target_rpy.copy(), self._t,
                           self._done, self.layout, tracker)  # fmt: skip

    def restore(self, snapshot: SimSnapshot) -> None:
        """Continue from `snapshot` (taken on an env of the same task, possibly another instance)."""
        if snapshot.task != self.task.name:
            raise ValueError(f"a {snapshot.task} snapshot cannot be restored into a {self.task.name} env")
        if self.success is None:
            self.success = SuccessTracker(self)
        mujoco.mj_setState(self.model, self.data, snapshot.physics, mujoco.mjtState.mjSTATE_INTEGRATION)
        mujoco.mj_forward(self.model, self.data)
        self._target_pos, self._target_rpy = snapshot.target_pos.copy(), snapshot.target_rpy.copy()
        self._t, self._done, self.layout = snapshot.t, snapshot.done, snapshot.layout
        for key, value in snapshot.tracker.items():
            setattr(self.success, key, copy.deepcopy(value))
        self._warnings = self._warning_counts()  # only warnings raised after the restore end an episode

    def close(self) -> None:
        with _GL_LOCK:
            for renderer in (self._renderer, self._depth_renderer):
                if renderer is not None:
                    renderer.close()
            self._renderer = self._depth_renderer = None

    # --- observation and rendering ---------------------------------------------------------------------------

    def observe(self) -> Observation:
        """The current observation, without stepping."""
        d = self.data
        state = self.observe_state()
        poses = {name: np.concatenate([d.xpos[b], d.xquat[b]]) for name, b in self._object_body.items()}
        start = time.perf_counter()
        rgb = self.render() if self.render_rgb else None
        depth = self.render_depth_map() if self.render_depth else None
        self.last_render_seconds = time.perf_counter() - start  # the steering loop reports render time apart
        return Observation(t=self._t, state=state, object_poses=poses, rgb=rgb, depth=depth)

    def observe_state(self) -> np.ndarray:
        """(7,) proprioception now (see envs.base.STATE_NAMES), without rendering."""
        d = self.data
        rpy = rpy_from_matrix(d.xmat[self._gripper_body].reshape(3, 3))
        opening = float(np.mean([d.qpos[q] for q in self._finger_qpos]) / FINGER_MAX)
        return np.concatenate([d.site_xpos[self._tcp], rpy, [opening]])

    def render(self, scene_option: mujoco.MjvOption | None = None) -> np.ndarray:
        with _GL_LOCK:
            if self._renderer is None:
                self._renderer = mujoco.Renderer(self.model, self.image_size, self.image_size)
            self._renderer.update_scene(self.data, camera=CAMERA_NAME, scene_option=scene_option)
            return self._renderer.render()

    def render_depth_map(self) -> np.ndarray:
        with _GL_LOCK:
            if self._depth_renderer is None:
                self._depth_renderer = mujoco.Renderer(self.model, self.image_size, self.image_size)
                self._depth_renderer.enable_depth_rendering()
            self._depth_renderer.update_scene(self.data, camera=CAMERA_NAME)
            return self._depth_renderer.render().astype(np.float32)

    def render_marker(self, position: np.ndarray) -> np.ndarray:
        """Render only the calibration marker (a 6 mm sphere, geom group 4) at a world point, on black.
        Used to check that `camera.project` agrees with the renderer."""
        self.data.mocap_pos[self._marker] = position
        mujoco.mj_kinematics(self.model, self.data)
        option = mujoco.MjvOption()
        option.geomgroup[:] = [0, 0, 0, 0, 1, 0]
        return self.render(scene_option=option)

    # --- safety ------------------------------------------------------------------------------------------------

    def _warning_counts(self) -> np.ndarray:
        return np.array([w.number for w in self.data.warning])

    def _failure(self) -> str | None:
        d = self.data
        counts = self._warning_counts()
        if np.any(counts > self._warnings):
            kinds = [mujoco.mjtWarning(i).name for i in np.flatnonzero(counts > self._warnings)]
            self._warnings = counts
            return f"physics unstable: MuJoCo warnings {kinds}"
        if not (np.all(np.isfinite(d.qpos)) and np.all(np.isfinite(d.qvel))):
            return "physics unstable: non-finite state"
        linear = float(np.max(np.abs(d.qvel[self._linear_dof])))
        angular = float(np.max(np.abs(d.qvel[~self._linear_dof])))
        if linear > MAX_LINEAR_SPEED or angular > MAX_ANGULAR_SPEED:
            return f"physics unstable: speeds {linear:.1f} m/s, {angular:.1f} rad/s"
        for name, body in self._object_body.items():
            if d.xpos[body][2] < LOST_BELOW_Z:
                return f"{name} left the table"
        return None
