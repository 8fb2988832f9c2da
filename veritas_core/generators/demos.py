"""Scripted-expert demonstrations -> a LeRobot v3 dataset, the pretraining data of the embedded policy.

Frame t of an episode holds the observation before action t (proprioception and the encoder's
`observation.environment_state`) and the action executed at t; the instruction is the frame's `task`. Only episodes
that succeed at the final step are kept, as a human teleoperator's failed attempts would be discarded, and each
ends IDLE_TAIL frames after the expert has retreated, as a teleoperated recording stops when the operator is done:
a long tail of "hold still, gripper open, above the table" frames taught the policy to stop right after its
first approach (measured: 0% success with the tail, the policy idling at hover height from step 4).
They are written by veritas_core.data.lerobot_io, the one LeRobot writer.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from veritas_core.dataset_format import (  # noqa: F401 - re-exported: the names generators/ has always given them
    ACTION,
    FPS,
    GROUNDING_FILE,
    GROUNDING_PX_FILE,
    IDLE_TAIL,
    OBS_ENV_STATE,
    OBS_STATE,
    Demo,
)
from veritas_core.envs.expert_episodes import run_expert_episode
from veritas_core.envs.tabletop.corpus import phrasing
from veritas_core.envs.tabletop.env import TabletopEnv
from veritas_core.envs.workers import map_in_workers
from veritas_core.generators.features import SCENE_CLASSES, FeatureEncoder
from veritas_core.images import encode_png
from veritas_core.perception.color_detector import detect_objects


def demo_job(
    task: str,
    seeds: list[int],
    noise: float,
    encoder: FeatureEncoder,
    image_size: int,
    styled: bool = False,
    phrased: bool = False,
) -> list:
    """Worker job: expert episodes on random layouts `seeds`; returns (seed, Demo or None if it failed).
    `styled`: an operator strategy per seed; `phrased`: an instruction phrasing per seed (the pretraining corpus)."""
    env = TabletopEnv(task, image_size=image_size)
    results = []
    for seed in seeds:
        episode = run_expert_episode(env, seed=seed, noise=noise, expert_seed=seed, keep_frames=True, styled=styled)
        instruction = phrasing(task, seed) if phrased else env.instruction
        if not episode.success:
            results.append((seed, None))
            continue
        end = episode.length if episode.idle_from is None else min(episode.length, episode.idle_from + IDLE_TAIL)
        frames = episode.frames[:end]  # frame t is the observation before action t
        states = episode.states[:end]
        env_states = np.stack(
            [encoder.environment_state(f, instruction, x[:3]) for f, x in zip(frames, states, strict=True)]
        )
        grounding = None
        if encoder.kind == "scene":
            grounding = (SCENE_CLASSES.index(env.task.source), SCENE_CLASSES.index(env.task.target))
        # PNG, not arrays: a corpus of frames crosses from the workers at a tenth of the size
        pngs = [encode_png(f) for f in frames] if encoder.reads_frames else None
        located = np.stack([_where(f, env.task.source, env.task.target) for f in frames]) if pngs else None
        demo = Demo(task, instruction, seed, states, env_states, episode.actions[:end], grounding, pngs, located)
        results.append((seed, demo))
    env.close()
    return results


def _where(rgb: np.ndarray, source: str, target: str) -> np.ndarray:
    """GROUNDING_PX_FILE's row of one frame: (visible, u, v) of the source, then of the target, u and v in [-1, 1]."""
    detections = detect_objects(rgb, (source, target))
    out = np.zeros(6, dtype=np.float32)
    for i, name in enumerate((source, target)):
        d = detections[name]
        if d.visible:
            u, v = d.centroid / np.array([rgb.shape[1] - 1, rgb.shape[0] - 1]) * 2 - 1
            out[3 * i : 3 * i + 3] = (1.0, u, v)
    return out


def collect_demos(
    tasks: tuple[str, ...] | dict[str, int],
    per_task: int,
    noise: float,
    first_seed: int,
    encoder: FeatureEncoder,
    image_size: int = 128,
    workers: int = 2,
    max_attempts_factor: int = 5,
    styled: bool = False,
    phrased: bool = False,
    on_progress: Callable[[str, int, int], None] | None = None,
) -> dict[str, list[Demo]]:
    """`per_task` successful expert demonstrations per task (or a task -> count mapping: a corpus), from
    consecutive random-layout seeds; `on_progress` gets ("expert demonstrations", kept, wanted)."""
    wanted = dict(tasks) if isinstance(tasks, dict) else dict.fromkeys(tasks, per_task)
    demos: dict[str, list[Demo]] = {t: [] for t in wanted}
    next_seed = dict.fromkeys(wanted, first_seed)
    total, kept, running = sum(wanted.values()), [0], []

    def keep(index: int, results: list) -> None:  # as each job finishes: keep its successes, say how many
        task = running[index][0]
        had = min(len(demos[task]), wanted[task])
        demos[task] += [demo for _, demo in results if demo is not None]
        kept[0] += min(len(demos[task]), wanted[task]) - had
        if on_progress:
            on_progress("expert demonstrations", kept[0], total)

    while any(len(demos[t]) < wanted[t] for t in wanted):
        jobs = []
        for task, count in wanted.items():
            missing = count - len(demos[task])
            if missing <= 0:
                continue
            if next_seed[task] - first_seed >= max(count * max_attempts_factor, 10):
                raise RuntimeError(
                    f"{task}: only {len(demos[task])} of {count} expert demos succeeded in "
                    f"{next_seed[task] - first_seed} attempts at noise {noise}; lower pretrain.demo_noise"
                )
            seeds = list(range(next_seed[task], next_seed[task] + missing))
            next_seed[task] += missing
            halves = [seeds[: len(seeds) // 2], seeds[len(seeds) // 2 :]] if len(seeds) > 1 else [seeds]
            jobs += [(task, half, noise, encoder, image_size, styled, phrased) for half in halves if half]
        running[:] = jobs
        map_in_workers(demo_job, jobs, workers, on_done=keep)
    return {task: sorted(items, key=lambda d: d.seed)[: wanted[task]] for task, items in demos.items()}
