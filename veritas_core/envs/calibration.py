"""Does the camera model agree with the renderer? Project world points and compare with rendered markers."""

from __future__ import annotations

import numpy as np

from veritas_core.envs.tabletop.env import TabletopEnv


def calibration_grid() -> np.ndarray:
    """27 points spanning the workspace: 3 x 3 in the table plane at 3 heights (table top to 20 cm)."""
    xs, ys, zs = (0.22, 0.4, 0.6), (-0.25, 0.0, 0.25), (0.0, 0.08, 0.2)
    return np.array([[x, y, z] for x in xs for y in ys for z in zs])


def projection_errors(env: TabletopEnv, points: np.ndarray) -> np.ndarray:
    """Pixel distance between camera.project(p) and the intensity centroid of a marker rendered at p."""
    rows, cols = np.mgrid[: env.image_size, : env.image_size]
    errors = []
    for point in points:
        weight = env.render_marker(point)[..., 0].astype(float)  # a magenta sphere on black
        if weight.sum() == 0:
            raise ValueError(f"marker at {point.tolist()} is outside the image")
        centroid = np.array([(cols * weight).sum(), (rows * weight).sum()]) / weight.sum()
        pixel, _ = env.camera.project(point)
        errors.append(float(np.linalg.norm(pixel - centroid)))
    return np.array(errors)


def calibration_report(image_size: int = 128) -> dict:
    env = TabletopEnv("stack_cube", image_size=image_size)
    env.reset(layout=0)
    errors = projection_errors(env, calibration_grid())
    env.close()
    return {
        "image_size": image_size,
        "points": len(errors),
        "mean_px": float(errors.mean()),
        "median_px": float(np.median(errors)),
        "max_px": float(errors.max()),
        "camera": env.camera.to_dict(),
    }
