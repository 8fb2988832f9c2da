"""Contact sheets: frames of one expert episode per task, tiled into a PNG a person can look at.

Each tile is the verifier's camera view, upscaled; the red trail is the tool centre point projected with the
calibrated camera model, so a sheet also shows at a glance that projection and rendering agree.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from veritas_core.atomic_io import atomic_write_bytes
from veritas_core.envs.expert_episodes import run_expert_episode
from veritas_core.envs.tabletop.env import TabletopEnv


def contact_sheet(
    task: str, out_path: str | Path, *, layout: int = 0, image_size: int = 128, tiles: int = 12, columns: int = 6
) -> dict:
    env = TabletopEnv(task, image_size=image_size)
    episode = run_expert_episode(env, layout=layout, keep_frames=True)
    pixels, _ = env.camera.project(episode.states[:, :3])
    env.close()
    scale = max(1, 256 // image_size)
    picks = np.linspace(0, len(episode.frames) - 1, tiles).round().astype(int)
    rendered = []
    for t in picks:
        tile = cv2.resize(episode.frames[t], None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
        tile = np.ascontiguousarray(tile[:, :, ::-1])  # OpenCV draws in BGR
        trail = ((pixels[: t + 1] + 0.5) * scale).round().astype(int)
        cv2.polylines(tile, [trail.reshape(-1, 1, 2)], False, (40, 40, 230), 1, cv2.LINE_AA)
        cv2.circle(tile, tuple(trail[-1]), 3, (40, 40, 230), -1, cv2.LINE_AA)
        cv2.putText(tile, f"t={t}", (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
        rendered.append(tile)
    rows = [np.concatenate(rendered[i : i + columns], axis=1) for i in range(0, len(rendered), columns)]
    sheet = np.concatenate(rows, axis=0)
    header = np.full((28, sheet.shape[1], 3), 30, np.uint8)
    verdict = "success" if episode.success else f"FAILED ({episode.failure_reason or 'not placed'})"
    text = f'{task} | "{env.instruction}" | {episode.layout_label} | scripted expert: {verdict}'
    cv2.putText(header, text, (6, 19), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    ok, png = cv2.imencode(".png", np.concatenate([header, sheet], axis=0))
    if not ok:
        raise RuntimeError("PNG encoding failed")
    atomic_write_bytes(out_path, png.tobytes())
    return {"task": task, "path": str(out_path), "success": episode.success, "length": episode.length}
