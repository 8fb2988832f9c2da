"""Unsteered policy rollouts: the base policy's success rate and the diversity of its samples.

At every decision the generator is asked for `n_samples` chunks; the first is executed for `exec_horizon` steps
(the first sample of N independent draws is distributed exactly as a single draw, and with the same seed it is the
very same chunk, so this is the plain policy). The others only measure diversity: the spread of the N chunk
endpoints (forecast by summing each chunk's translation deltas) and how often the N disagree on the gripper.
The steering issue grows this loop into Best-of-N with a verifier.
"""

from __future__ import annotations

import numpy as np

from veritas_core.envs.tabletop.env import TabletopEnv
from veritas_core.envs.tabletop.tasks import TASKS
from veritas_core.envs.workers import map_in_workers
from veritas_core.stats import rate_with_interval
from veritas_core.steering import EpisodeSpec


def collection_episodes(task: str, count: int, first_seed: int, sample_seed: int = 0) -> list[EpisodeSpec]:
    """Random layouts from `first_seed` for steered data collection."""
    return [EpisodeSpec(task, None, first_seed + i, sample_seed * 1_000 + i) for i in range(count)]


def evaluation_episodes(task: str, count: int, first_seed: int, sample_seed: int = 0) -> list[EpisodeSpec]:
    """The fixed configurations first (up to 24), then random layouts from `first_seed` (disjoint from the
    demonstration seeds, which start at 0)."""
    n_fixed = min(count, TASKS[task].n_fixed_layouts)
    specs = [EpisodeSpec(task, i, None, sample_seed + i) for i in range(n_fixed)]
    specs += [EpisodeSpec(task, None, first_seed + i, sample_seed + n_fixed + i) for i in range(count - n_fixed)]
    return specs


def chunk_spread(chunks: np.ndarray) -> tuple[float, float]:
    """(RMS distance in metres of the N forecast chunk endpoints from their mean, share of the N that disagree
    with the majority on whether the gripper closes somewhere in the chunk)."""
    endpoints = chunks[:, :, :3].sum(axis=1)  # (N, 3)
    rms = float(np.sqrt(((endpoints - endpoints.mean(axis=0)) ** 2).sum(axis=1).mean()))
    closes = (chunks[:, :, 6] < 0.5).any(axis=1)
    disagree = float(min(closes.mean(), 1 - closes.mean()))
    return rms, disagree


def run_policy_episode(env: TabletopEnv, generator, spec: EpisodeSpec, exec_horizon: int, n_samples: int) -> dict:
    generator.reset()
    obs = env.reset(layout=spec.layout, seed=spec.seed)
    spreads, disagreements, sample_seconds = [], [], []
    decision = 0
    while True:
        batch = generator.sample(obs, env.instruction, n_samples, seed=spec.sample_seed * 1000 + decision)
        sample_seconds.append(batch.seconds)
        if n_samples > 1:
            rms, disagree = chunk_spread(batch.actions)
            spreads.append(rms)
            disagreements.append(disagree)
        for action in batch.actions[0, :exec_horizon]:
            result = env.step(action)
            obs = result.observation
            if result.done:
                break
        decision += 1
        if result.done:
            break
    info = result.info
    return {
        "label": spec.label,
        "task": spec.task,
        "success": bool(info["success"]),
        "first_success_step": info["first_success_step"],
        "length": obs.t,
        "failure_reason": info.get("failure_reason"),
        "grasped": bool(info["ever_grasped"]),
        "moved_correct_obj": bool(info["moved_correct_obj"]),
        "moved_wrong_obj": bool(info["moved_wrong_obj"]),
        "endpoint_spread_m": float(np.median(spreads)) if spreads else None,
        "gripper_disagreement": float(np.mean(disagreements)) if disagreements else None,
        "sample_seconds_median": float(np.median(sample_seconds)),
    }


def policy_episodes_job(
    checkpoint: str, specs: list[EpisodeSpec], exec_horizon: int, n_samples: int, noise_scale: float, image_size: int
) -> list[dict]:
    """Worker job: load the checkpoint once, run the episodes (all of one task)."""
    import torch

    from veritas_core.generators.lerobot_adapter import LeRobotGenerator

    torch.set_num_threads(1)
    generator = LeRobotGenerator(checkpoint, noise_scale=noise_scale)
    env = TabletopEnv(specs[0].task, image_size=image_size)
    results = [run_policy_episode(env, generator, spec, exec_horizon, n_samples) for spec in specs]
    env.close()
    return results


def evaluate_policy(
    checkpoint: str,
    tasks: tuple[str, ...],
    episodes_per_task: int,
    first_seed: int,
    *,
    exec_horizon: int = 4,
    n_samples: int = 1,
    noise_scale: float = 1.0,
    image_size: int = 128,
    workers: int = 2,
) -> dict:
    """Unsteered success per task with 95% Clopper-Pearson intervals, and the sample-spread figures."""
    jobs = []
    for task in tasks:
        specs = evaluation_episodes(task, episodes_per_task, first_seed)
        half = len(specs) // 2
        for part in (specs[:half], specs[half:]):
            if part:
                jobs.append((str(checkpoint), part, exec_horizon, n_samples, noise_scale, image_size))
    episodes = [e for batch in map_in_workers(policy_episodes_job, jobs, workers) for e in batch]
    report: dict = {
        "checkpoint": str(checkpoint), "episodes_per_task": episodes_per_task, "first_seed": first_seed,
        "exec_horizon": exec_horizon, "n_samples": n_samples, "noise_scale": noise_scale, "tasks": {},
    }  # fmt: skip
    for task in tasks:
        mine = [e for e in episodes if e["task"] == task]
        entry = rate_with_interval(sum(e["success"] for e in mine), len(mine))
        entry["grasped"] = float(np.mean([e["grasped"] for e in mine]))
        entry["moved_wrong_obj"] = float(np.mean([e["moved_wrong_obj"] for e in mine]))
        spreads = [e["endpoint_spread_m"] for e in mine if e["endpoint_spread_m"] is not None]
        entry["endpoint_spread_cm_median"] = float(np.median(spreads) * 100) if spreads else None
        disagreements = [e["gripper_disagreement"] for e in mine if e["gripper_disagreement"] is not None]
        entry["gripper_disagreement_mean"] = float(np.mean(disagreements)) if disagreements else None
        report["tasks"][task] = entry
    all_wins = sum(e["success"] for e in episodes)
    report["overall"] = rate_with_interval(all_wins, len(episodes))
    report["episodes"] = episodes
    return report
