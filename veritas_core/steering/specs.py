"""Which episodes a batch runs (layouts and sampling seeds), and the spread of the policy's N samples.

Every episode, steered or not, runs through the batch runner (`veritas_core.pipeline.flywheel.rollouts`: a batch id,
resume, a lock); these are the specs it runs and one figure computed afterwards from what the store kept.

Sampling seeds follow one rule: the k-th repeat of a layout list samples with seeds k * 1,000 + i, and decision d
of an episode with seed s draws its chunks with seed s * 100,003 + d (`veritas_core.steering.episode`). The plain policy
is the same episodes whether a flywheel, an experiment or `veritas spread` asks for it.
"""

from __future__ import annotations

import numpy as np

from veritas_core.envs.tabletop.tasks import TASKS
from veritas_core.steering.episode import EpisodeSpec

REPEAT_STRIDE = 1_000
# The test split's layouts: random, from a seed range no other split, collection or demonstration uses, and none of
# the fixed layouts (which every development evaluation starts with).
TEST_SPLIT_SEED = 9_000_000  # sampling seeds of the k-th repeat start here: at most this many episodes per batch


def _sample_seed(repeat: int, i: int) -> int:
    if i >= REPEAT_STRIDE:
        raise ValueError(f"at most {REPEAT_STRIDE} episodes per task in one batch (seeds of repeats would overlap)")
    return repeat * REPEAT_STRIDE + i


def collection_episodes(task: str, count: int, first_seed: int, repeat: int = 0) -> list[EpisodeSpec]:
    """Random layouts from `first_seed` for steered data collection."""
    return [EpisodeSpec(task, None, first_seed + i, _sample_seed(repeat, i)) for i in range(count)]


def evaluation_episodes(task: str, count: int, first_seed: int, repeat: int = 0) -> list[EpisodeSpec]:
    """The fixed configurations first (up to 24), then random layouts from `first_seed` (disjoint from the
    demonstration seeds, which start at 0)."""
    n_fixed = min(count, TASKS[task].n_fixed_layouts)
    specs = [EpisodeSpec(task, i, None, _sample_seed(repeat, i)) for i in range(n_fixed)]
    specs += [EpisodeSpec(task, None, first_seed + i, _sample_seed(repeat, n_fixed + i))
              for i in range(count - n_fixed)]  # fmt: skip
    return specs


def test_split_episodes(task: str, count: int, repeat: int = 0) -> list[EpisodeSpec]:
    """The test split: `count` random layouts from TEST_SPLIT_SEED, no fixed layouts."""
    return [EpisodeSpec(task, None, TEST_SPLIT_SEED + i, _sample_seed(repeat, i)) for i in range(count)]


def chunk_spread(chunks: np.ndarray) -> tuple[float, float]:
    """(RMS distance in metres of the N forecast chunk endpoints from their mean, share of the N that disagree
    with the majority on whether the gripper closes somewhere in the chunk)."""
    endpoints = chunks[:, :, :3].sum(axis=1)  # (N, 3)
    rms = float(np.sqrt(((endpoints - endpoints.mean(axis=0)) ** 2).sum(axis=1).mean()))
    closes = (chunks[:, :, 6] < 0.5).any(axis=1)
    disagree = float(min(closes.mean(), 1 - closes.mean()))
    return rms, disagree


def candidate_spread(store, episode_ids: list[str]) -> dict[str, dict]:
    """Per episode, from the N candidates the store kept at every decision: the median endpoint spread (metres)
    and the mean gripper disagreement (`chunk_spread`); None where decisions drew a single chunk."""
    steps = store.steps(episode_ids, columns=["candidates"]).to_pylist()
    per_episode: dict[str, list[tuple[float, float]]] = {e: [] for e in episode_ids}
    for step in steps:
        candidates = step["candidates"]
        if candidates and len(candidates) > 1:
            per_episode[step["episode_id"]].append(chunk_spread(np.asarray(candidates).reshape(len(candidates), -1, 7)))
    out = {}
    for episode, spreads in per_episode.items():
        out[episode] = {
            "endpoint_spread_m": float(np.median([s[0] for s in spreads])) if spreads else None,
            "gripper_disagreement": float(np.mean([s[1] for s in spreads])) if spreads else None,
        }
    return out
