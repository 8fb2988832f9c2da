"""Where a task's objects start: the 24 fixed configurations of each SimplerEnv task and seeded random layouts,
for the evaluation tasks and the corpus's pairs alike (tasks.py holds the protocol, corpus.py the pairs).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from veritas_core.envs.tabletop.corpus import task_index, task_spec
from veritas_core.envs.tabletop.scene import OBJECTS, TABLE_CENTER
from veritas_core.envs.tabletop.tasks import TaskSpec

LAYOUT_CLEARANCE = 0.03  # between footprint circles: grasps fail when objects crowd the jaws (FACTS.md: 3.5 cm)
WORKSPACE_X = (0.20, 0.66)  # where object centres may go (inside the table, in view, in reach)
WORKSPACE_Y = (-0.30, 0.30)
TASK_AREA_X = (0.28, 0.56)  # where the source and target of a random layout go
TASK_AREA_Y = (-0.20, 0.20)


@dataclass(frozen=True)
class Layout:
    """Where every object starts: name -> (x, y, yaw). `label` says which configuration or seed made it."""

    poses: dict[str, tuple[float, float, float]]
    label: str


def _fits(name: str, xy: np.ndarray, placed: dict[str, tuple[float, float, float]]) -> bool:
    radius = OBJECTS[name].footprint
    for other, (ox, oy, _) in placed.items():
        if np.hypot(xy[0] - ox, xy[1] - oy) < radius + OBJECTS[other].footprint + LAYOUT_CLEARANCE:
            return False
    return True


def _place_distractors(
    rng: np.random.Generator, task: TaskSpec, placed: dict[str, tuple[float, float, float]]
) -> dict[str, tuple[float, float, float]] | None:
    """Rejection-sample the other objects around the task's pair, largest first; None if they do not fit."""
    others = sorted((n for n in OBJECTS if n not in placed), key=lambda n: -OBJECTS[n].footprint)
    for name in others:
        r = OBJECTS[name].footprint
        for _ in range(400):
            xy = rng.uniform([WORKSPACE_X[0] + r * 0.5, WORKSPACE_Y[0] + r], [WORKSPACE_X[1], WORKSPACE_Y[1] - r])
            if _fits(name, xy, placed):
                placed[name] = (float(xy[0]), float(xy[1]), float(rng.uniform(-np.pi, np.pi)))
                break
        else:
            return None
    return placed


def _spec_and_index(task_name: str) -> tuple[TaskSpec, int]:
    return task_spec(task_name), task_index(task_name)


def fixed_layout(task_name: str, index: int) -> Layout:
    """Configuration `index` of the task's 24: source and target on opposite sides of the table centre, the
    source at one of the fixed yaws; distractors drawn once from a seed fixed by (task, index)."""
    task, task_number = _spec_and_index(task_name)
    if not 0 <= index < task.n_fixed_layouts:
        raise ValueError(f"{task_name} has fixed layouts 0..{task.n_fixed_layouts - 1}, got {index}")
    position, yaw_index = divmod(index, len(task.source_yaws))
    angle = 2 * np.pi * position / task.n_positions + np.pi / task.n_positions
    direction = np.array([np.cos(angle), np.sin(angle)])
    center = np.array(TABLE_CENTER)
    src_xy = center + 0.115 * direction * np.array([0.8, 1.0])
    tgt_xy = center - 0.11 * direction * np.array([0.8, 1.0])
    base = {
        task.source: (float(src_xy[0]), float(src_xy[1]), float(task.source_yaws[yaw_index])),
        task.target: (float(tgt_xy[0]), float(tgt_xy[1]), 0.0),
    }
    seed = 7919 * (task_number + 1) + index
    for attempt in range(100):
        placed = _place_distractors(np.random.default_rng([seed, attempt]), task, dict(base))
        if placed is not None:
            return Layout(placed, f"{task_name}/fixed/{index}")
    raise RuntimeError(f"could not place distractors for {task_name} fixed layout {index}")


def random_layout(task_name: str, seed: int) -> Layout:
    """A seeded random layout: source and target anywhere in the task area, then the distractors."""
    task, task_number = _spec_and_index(task_name)
    rng = np.random.default_rng([seed, task_number, 17])
    for _ in range(500):
        src = rng.uniform([TASK_AREA_X[0], TASK_AREA_Y[0]], [TASK_AREA_X[1], TASK_AREA_Y[1]])
        tgt = rng.uniform([TASK_AREA_X[0], TASK_AREA_Y[0]], [TASK_AREA_X[1], TASK_AREA_Y[1]])
        base = {task.source: (float(src[0]), float(src[1]), float(rng.uniform(-np.pi, np.pi)))}
        if not _fits(task.target, tgt, base):
            continue
        base[task.target] = (float(tgt[0]), float(tgt[1]), float(rng.uniform(-np.pi, np.pi)))
        placed = _place_distractors(rng, task, base)
        if placed is not None:
            return Layout(placed, f"{task_name}/random/{seed}")
    raise RuntimeError(f"could not sample a layout for {task_name} seed {seed}")
