"""A constructed generator for steering tests: the scripted expert's action hidden among decoys."""

from __future__ import annotations

import numpy as np

from veritas_core.generators.base import ChunkBatch


class ExpertAmongDecoys:
    """A constructed generator: one candidate (never row 0) is the scripted expert's next action, held over the
    chunk; the others are that action with its horizontal motion turned by 60-180 degrees (going somewhere
    else at the same speed). The expert reads privileged state: tests only."""

    def __init__(self, env) -> None:
        from veritas_core.envs.tabletop.expert import ScriptedExpert

        self.env, self.expert_cls, self.expert = env, ScriptedExpert, None

    def reset(self) -> None:
        self.expert = None

    def sample(self, observation, instruction, n, seed=None) -> ChunkBatch:
        if self.expert is None:
            self.expert = self.expert_cls(self.env.task)
        rng = np.random.default_rng(seed)
        action = self.expert.act(observation)
        chunks = np.repeat(action[None, None], n, axis=0).repeat(2, axis=1)
        angles = rng.uniform(np.pi / 3, np.pi, n) * rng.choice([-1, 1], n)
        c, s = np.cos(angles), np.sin(angles)
        dx, dy = action[0], action[1]
        chunks[:, :, 0] = (c * dx - s * dy)[:, None]
        chunks[:, :, 1] = (s * dx + c * dy)[:, None]
        chunks[1 + (seed or 0) % (n - 1)] = action
        return ChunkBatch(chunks, 0.0)


class ExpertGenerator:
    """The scripted expert as a one-action "policy" (privileged: tests only), optionally noisy, so that steering
    episodes with realistic grasps and placements can be logged to a store without a trained policy."""

    def __init__(self, env, noise: float = 0.0) -> None:
        from veritas_core.envs.tabletop.expert import ScriptedExpert

        self.env, self.expert_cls, self.noise, self.expert = env, ScriptedExpert, noise, None

    def reset(self) -> None:
        self.expert = None

    def sample(self, observation, instruction, n, seed=None) -> ChunkBatch:
        if self.expert is None:
            self.expert = self.expert_cls(self.env.task, noise=self.noise, seed=seed or 0)
        action = self.expert.act(observation)
        return ChunkBatch(np.repeat(action[None, None], n, axis=0), 0.0)
