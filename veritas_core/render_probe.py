"""A tiny MuJoCo scene rendered offscreen: proves the GL backend works and times a frame.

Used by `veritas doctor` (does a frame come out?) and `veritas bench render` (how long does one take?).
"""

from __future__ import annotations

import time

import numpy as np

_PROBE_XML = """
<mujoco>
  <visual><quality shadowsize="{shadowsize}"/></visual>
  <worldbody>
    <light pos="0 0 1.5" dir="0 0 -1" castshadow="{castshadow}"/>
    <geom type="plane" size="1 1 0.01" rgba="0.6 0.6 0.6 1"/>
    <body pos="0 0 0.1"><freejoint/><geom type="box" size="0.05 0.05 0.05" rgba="0.9 0.1 0.1 1"/></body>
    <camera name="probe" pos="0.4 -0.4 0.4" xyaxes="1 1 0 -0.5 0.5 1"/>
  </worldbody>
</mujoco>
"""


def render_probe_frames(size: int = 128, frames: int = 1, shadows: bool = False) -> tuple[np.ndarray, list[float]]:
    """Render `frames` frames of the probe scene; returns the last frame (H, W, 3 uint8) and per-frame seconds."""
    import mujoco  # imported here: MUJOCO_GL must be set before the first import

    xml = _PROBE_XML.format(castshadow=str(shadows).lower(), shadowsize=2048 if shadows else 0)
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    seconds = []
    with mujoco.Renderer(model, height=size, width=size) as renderer:
        for _ in range(frames):
            start = time.perf_counter()
            renderer.update_scene(data, camera="probe")
            image = renderer.render()
            seconds.append(time.perf_counter() - start)
    return image, seconds
