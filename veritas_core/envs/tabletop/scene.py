"""The tabletop scene as MJCF: a table, eight household objects, a mocap-welded parallel-jaw gripper, a camera.

World frame: the table top is z = 0, x points away from the robot's base, y to its left. Every task's scene holds
all eight objects, so the other tasks' objects are the distractors. Objects differ in shape and in hue so that they
are recognisable at 128x128 (and separable by an HSV mask, which the object tracker relies on later).

Contact settings are the ones measured here to make grasps hold (../shared/FACTS.md): finger position actuators
kp=300, pad friction 2.0 with condim 4, elliptic cones with impratio 10, solref "0.01 1", solimp "0.95 0.99 0.001",
gravity compensation on the gripper, fingers excluded from self-collision.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from veritas_core.envs.camera import look_at_xyaxes

TIMESTEP_S = 0.002
FINGER_MAX = 0.045  # half opening, metres: the jaws open to 9 cm
TCP_TO_TIP = 0.005  # the tool centre point sits 5 mm above the finger tips
CAMERA_NAME = "third_person"
CAMERA_POS = np.array([0.95, 0.0, 0.52])
CAMERA_TARGET = np.array([0.40, 0.0, 0.0])
CAMERA_FOVY_DEG = 58.0
TABLE_HALF = (0.40, 0.45)  # table top half extents around its centre
TABLE_CENTER = (0.42, 0.0)


@dataclass(frozen=True)
class ObjectSpec:
    """One object: its look, size and the numbers the success rule and the layout sampler need."""

    name: str
    rgba: tuple[float, float, float, float]
    rest_z: float  # height of the body origin above the table when resting upright
    half_height: float  # vertical half extent (the success rule's z offsets)
    bbox_xy: tuple[float, float]  # full xy extents at yaw 0 (the success rule's half-diagonal tolerance)
    footprint: float  # radius of the xy bounding circle (layout clearance)
    mass: float
    geoms: str  # MJCF geoms in the body frame; {rgba} and {name} are filled in
    com_z: float = 0.0  # centre of mass above the body origin (the basket's origin is its bottom)

    @property
    def half_diagonal_xy(self) -> float:
        return float(np.hypot(*self.bbox_xy) / 2)


def _rgba(c: tuple[float, ...]) -> str:
    return " ".join(f"{v:g}" for v in c)


OBJECTS: dict[str, ObjectSpec] = {
    spec.name: spec
    for spec in [
        ObjectSpec(
            "spoon", (0.85, 0.2, 0.45, 1), 0.007, 0.007, (0.125, 0.034), 0.065, 0.04,
            '<geom name="{name}_handle" type="capsule" fromto="-0.06 0 0 0.015 0 0" size="0.007" rgba="{rgba}"/>'
            '<geom name="{name}_bowl" type="ellipsoid" pos="0.04 0 0" size="0.025 0.017 0.007" rgba="{rgba}"/>',
        ),
        ObjectSpec(
            "towel", (0.15, 0.3, 0.85, 1), 0.003, 0.003, (0.12, 0.12), 0.085, 0.2,
            '<geom name="{name}_cloth" type="box" size="0.06 0.06 0.003" rgba="{rgba}"/>',
        ),
        ObjectSpec(
            "carrot", (1.0, 0.45, 0.0, 1), 0.013, 0.013, (0.1, 0.026), 0.055, 0.05,
            '<geom name="{name}_root" type="capsule" fromto="-0.035 0 0 0.015 0 0" size="0.013" rgba="{rgba}"/>'
            '<geom name="{name}_tip" type="capsule" fromto="0.015 0 0 0.045 0 0" size="0.008" rgba="{rgba}"/>'
            '<geom name="{name}_leaves" type="box" pos="-0.052 0 0" size="0.006 0.012 0.004" rgba="0.3 0.42 0.1 1"'
            ' contype="0" conaffinity="0" mass="0"/>',
        ),
        ObjectSpec(
            "plate", (0.96, 0.96, 0.94, 1), 0.006, 0.006, (0.15, 0.15), 0.075, 0.3,
            '<geom name="{name}_disc" type="cylinder" size="0.075 0.006" rgba="{rgba}"/>',
        ),
        ObjectSpec(
            "green_cube", (0.1, 0.75, 0.2, 1), 0.015, 0.015, (0.03, 0.03), 0.022, 0.05,
            '<geom name="{name}_box" type="box" size="0.015 0.015 0.015" rgba="{rgba}"/>',
        ),
        ObjectSpec(
            "yellow_cube", (1.0, 0.92, 0.0, 1), 0.015, 0.015, (0.03, 0.03), 0.022, 0.08,
            '<geom name="{name}_box" type="box" size="0.015 0.015 0.015" rgba="{rgba}"/>',
        ),
        ObjectSpec(
            "eggplant", (0.42, 0.1, 0.55, 1), 0.021, 0.021, (0.1, 0.044), 0.055, 0.08,
            # Collides as a capsule (analytic contacts; an ellipsoid jittered at rest), looks like an ellipsoid.
            '<geom name="{name}_body" type="capsule" fromto="-0.024 0 0 0.024 0 0" size="0.021" rgba="{rgba}"'
            ' group="3"/>'
            '<geom name="{name}_look" type="ellipsoid" size="0.046 0.022 0.022" rgba="{rgba}" contype="0"'
            ' conaffinity="0" mass="0"/>'
            '<geom name="{name}_cap" type="cylinder" pos="0.048 0 0" zaxis="1 0 0" size="0.008 0.006"'
            ' rgba="0.3 0.42 0.1 1" contype="0" conaffinity="0" mass="0"/>',
        ),
        ObjectSpec(
            # A yellow wicker basket, darker and less saturated than the yellow cube so the two stay separable.
            "basket", (0.85, 0.66, 0.25, 1), 0.0, 0.048, (0.15, 0.11), 0.095, 0.4,
            '<geom name="{name}_floor" type="box" pos="0 0 0.003" size="0.075 0.055 0.003" rgba="{rgba}"/>'
            '<geom name="{name}_wall_px" type="box" pos="0.071 0 0.027" size="0.004 0.055 0.024" rgba="{rgba}"/>'
            '<geom name="{name}_wall_nx" type="box" pos="-0.071 0 0.027" size="0.004 0.055 0.024" rgba="{rgba}"/>'
            '<geom name="{name}_wall_py" type="box" pos="0 0.051 0.027" size="0.075 0.004 0.024" rgba="{rgba}"/>'
            '<geom name="{name}_wall_ny" type="box" pos="0 -0.051 0.027" size="0.075 0.004 0.024" rgba="{rgba}"/>',
            com_z=0.012,
        ),
    ]
}  # fmt: skip

_GRIPPER = """
    <body name="ee_mocap" mocap="true" pos="{x} {y} {z}"/>
    <body name="gripper" pos="{x} {y} {z}" gravcomp="1">
      <freejoint name="gripper_free"/>
      <site name="tcp" pos="0 0 0" size="0.004" rgba="1 0 0 0"/>
      <geom name="palm" type="box" pos="0 0 0.06" size="0.014 0.058 0.01" rgba="0.12 0.12 0.14 1" mass="0.3"/>
      <geom name="wrist" type="cylinder" pos="0 0 0.095" size="0.018 0.025" rgba="0.25 0.25 0.28 1" mass="0.2"/>
      <body name="finger_left" gravcomp="1">
        <joint name="finger_left" type="slide" axis="0 1 0" range="0 {fmax}" damping="4" armature="0.01"/>
        <geom name="pad_left" type="box" pos="0 0.006 0.02" size="0.011 0.006 0.025" rgba="0.3 0.3 0.33 1"
              friction="2 0.05 0.001" condim="4" mass="0.05"/>
      </body>
      <body name="finger_right" gravcomp="1">
        <joint name="finger_right" type="slide" axis="0 -1 0" range="0 {fmax}" damping="4" armature="0.01"/>
        <geom name="pad_right" type="box" pos="0 -0.006 0.02" size="0.011 0.006 0.025" rgba="0.3 0.3 0.33 1"
              friction="2 0.05 0.001" condim="4" mass="0.05"/>
      </body>
    </body>
"""


def scene_xml(image_size: int = 128) -> str:
    """The complete MJCF. Object poses are set at reset; the XML places them in a row out of the way."""
    cam_xyaxes = " ".join(f"{v:.6f}" for v in look_at_xyaxes(CAMERA_POS, CAMERA_TARGET))
    bodies = []
    for i, spec in enumerate(OBJECTS.values()):
        geoms = spec.geoms.format(name=spec.name, rgba=_rgba(spec.rgba))
        bodies.append(
            f'<body name="{spec.name}" pos="{0.3 + 0.05 * i:.3f} 0.6 {spec.rest_z + 0.001:.4f}">'
            f'<freejoint name="{spec.name}_free"/>{geoms}<inertial pos="0 0 {spec.com_z:g}" mass="{spec.mass:g}"'
            f' diaginertia="{_box_inertia(spec)}"/></body>'
        )
    off = max(image_size, 256)
    return f"""
<mujoco model="veritas_tabletop">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{TIMESTEP_S}" cone="elliptic" impratio="10" integrator="implicitfast"/>
  <visual>
    <quality shadowsize="0"/>
    <global offwidth="{off}" offheight="{off}"/>
    <headlight ambient="0.45 0.45 0.45" diffuse="0.5 0.5 0.5" specular="0.05 0.05 0.05"/>
  </visual>
  <default>
    <geom solref="0.01 1" solimp="0.95 0.99 0.001" friction="1 0.005 0.0001"/>
  </default>
  <worldbody>
    <light pos="0.4 0 1.2" dir="0 0 -1" castshadow="false" diffuse="0.4 0.4 0.4"/>
    <geom name="floor" type="plane" pos="0 0 -0.75" size="3 3 0.1" rgba="0.32 0.3 0.28 1"/>
    <geom name="table" type="box" pos="{TABLE_CENTER[0]} {TABLE_CENTER[1]} -0.02"
          size="{TABLE_HALF[0]} {TABLE_HALF[1]} 0.02" rgba="0.62 0.55 0.47 1"/>
    <camera name="{CAMERA_NAME}" mode="fixed" pos="{" ".join(map(str, CAMERA_POS))}" xyaxes="{cam_xyaxes}"
            fovy="{CAMERA_FOVY_DEG}"/>
    <body name="marker" mocap="true" pos="0 0 -0.5">
      <!-- Group 4 is never drawn by default: the marker appears only in renders that ask for it. -->
      <geom name="marker" type="sphere" size="0.006" rgba="1 0 1 1" group="4" contype="0" conaffinity="0"/>
    </body>
    {_GRIPPER.format(x=0.3, y=0.0, z=0.15, fmax=FINGER_MAX)}
    {"".join(bodies)}
  </worldbody>
  <contact>
    <exclude body1="gripper" body2="finger_left"/>
    <exclude body1="gripper" body2="finger_right"/>
    <exclude body1="finger_left" body2="finger_right"/>
  </contact>
  <equality>
    <weld name="ee_weld" body1="ee_mocap" body2="gripper" solref="0.01 1" solimp="0.95 0.99 0.001"/>
  </equality>
  <actuator>
    <position name="finger_left" joint="finger_left" kp="300" ctrlrange="0 {FINGER_MAX}"/>
    <position name="finger_right" joint="finger_right" kp="300" ctrlrange="0 {FINGER_MAX}"/>
  </actuator>
</mujoco>
"""


def _box_inertia(spec: ObjectSpec) -> str:
    """Diagonal inertia of the object's bounding box: explicit, so thin or hollow shapes stay well-conditioned."""
    lx, ly = spec.bbox_xy
    lz = 2 * spec.half_height
    m = spec.mass
    ixx, iyy, izz = (m / 12 * (ly**2 + lz**2), m / 12 * (lx**2 + lz**2), m / 12 * (lx**2 + ly**2))
    return f"{ixx:.3e} {iyy:.3e} {izz:.3e}"
