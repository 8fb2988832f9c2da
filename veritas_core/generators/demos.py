"""Scripted-expert demonstrations -> a LeRobot v3 dataset, the pretraining data of the embedded policy.

Frame t of an episode holds the observation before action t (proprioception and the encoder's
`observation.environment_state`) and the action executed at t; the instruction is the frame's `task`. Only episodes
that succeed at the final step are kept, as a human teleoperator's failed attempts would be discarded, and each
ends IDLE_TAIL frames after the expert has retreated, as a teleoperated recording stops when the operator is done:
a long tail of "hold still, gripper open, above the table" frames taught the policy to stop right after its
first approach (measured: 0% success with the tail, the policy idling at hover height from step 4).
The dataset is written into a temporary folder, finalized, and renamed into place: a killed run leaves no
half-written dataset (LeRobot's Parquet files have no footer until `finalize()`).
"""

from __future__ import annotations

import json
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from veritas_core.envs.base import ACTION_NAMES, STATE_NAMES
from veritas_core.envs.expert_episodes import run_expert_episode
from veritas_core.envs.tabletop.corpus import phrasing
from veritas_core.envs.tabletop.env import TabletopEnv
from veritas_core.envs.workers import map_in_workers
from veritas_core.generators.features import SCENE_CLASSES, FeatureEncoder

FPS = 5  # the suite's control rate
OBS_STATE = "observation.state"
OBS_ENV_STATE = "observation.environment_state"
ACTION = "action"
# Which scene slots each instruction's demonstrated task moved and placed onto (the operator's task label, as
# Bridge annotates every episode with its instruction), as {instruction: [source slot, target slot]} beside the
# dataset's own metadata: training-only supervision for the generalist's slot attention, never an input (see
# flow_policy's grounding_loss_weight). Written only with the scene encoder.
GROUNDING_FILE = "veritas_grounding.json"
IDLE_TAIL = 3


@dataclass
class Demo:
    task: str
    instruction: str
    seed: int
    states: np.ndarray  # (T, 7) observation before each action
    env_states: np.ndarray  # (T, D)
    actions: np.ndarray  # (T, 7) as executed
    grounding: tuple[int, int] | None = None  # (source slot, target slot) with the scene encoder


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
        demo = Demo(task, instruction, seed, states, env_states, episode.actions[:end], grounding)
        results.append((seed, demo))
    env.close()
    return results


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
) -> dict[str, list[Demo]]:
    """`per_task` successful expert demonstrations per task (or a task -> count mapping: a corpus), from
    consecutive random-layout seeds."""
    wanted = dict(tasks) if isinstance(tasks, dict) else dict.fromkeys(tasks, per_task)
    demos: dict[str, list[Demo]] = {t: [] for t in wanted}
    next_seed = dict.fromkeys(wanted, first_seed)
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
        for job, results in zip(jobs, map_in_workers(demo_job, jobs, workers), strict=True):
            demos[job[0]] += [demo for _, demo in results if demo is not None]
    return {task: sorted(items, key=lambda d: d.seed)[: wanted[task]] for task, items in demos.items()}


def dataset_features(env_state_dim: int) -> dict:
    return {
        OBS_STATE: {"dtype": "float32", "shape": (len(STATE_NAMES),), "names": list(STATE_NAMES)},
        OBS_ENV_STATE: {"dtype": "float32", "shape": (env_state_dim,), "names": None},
        ACTION: {"dtype": "float32", "shape": (len(ACTION_NAMES),), "names": list(ACTION_NAMES)},
    }


def write_lerobot_dataset(demos: list[Demo], root: Path, repo_id: str, env_state_dim: int) -> Path:
    """Write `demos` as a finalized LeRobot v3 dataset at `root` (which must not exist), atomically."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = Path(root)
    if root.exists():
        raise FileExistsError(f"{root} exists; datasets are immutable, pick a new name")
    root.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(dir=root.parent, prefix=f".{root.name}.")) / "dataset"
    try:
        dataset = LeRobotDataset.create(
            repo_id, fps=FPS, features=dataset_features(env_state_dim), root=staging,
            robot_type="veritas_tabletop_gripper", use_videos=False,
        )  # fmt: skip
        for demo in demos:
            for state, env_state, action in zip(demo.states, demo.env_states, demo.actions, strict=True):
                dataset.add_frame({
                    OBS_STATE: state.astype(np.float32),
                    OBS_ENV_STATE: env_state.astype(np.float32),
                    ACTION: action.astype(np.float32),
                    "task": demo.instruction,
                })  # fmt: skip
            dataset.save_episode()
        dataset.finalize()
        if demos and all(demo.grounding is not None for demo in demos):
            labels = {demo.instruction: list(demo.grounding) for demo in demos}
            (staging / "meta" / GROUNDING_FILE).write_text(json.dumps(labels, indent=1, sort_keys=True))
        staging.rename(root)
    finally:
        shutil.rmtree(staging.parent, ignore_errors=True)
    return root
