"""RoboMonkey-style steering: propose new candidates around the generator's samples, rank them with a learned
action scorer (veritas_core/verifiers/learned.py: R(s, a), trained on demonstration states with perturbed actions ranked
by distance to the demonstrated action).

RoboMonkey (Kwok et al., 2025) samples a few actions from a VLA, fits a Gaussian to them (the gripper by majority
vote), draws K candidates from it, and executes the one its learned verifier scores best. With action chunks:
the Gaussian is over the N chunks' first actions (position and rotation deltas); each proposal is the sampled
chunk nearest the mean, among those with the majority's gripper command, shifted by (draw - its first action) on
every step, so a proposal is a coherent chunk the robot can execute; the N originals stay in the pool. Proposals
are only offered to the scorer; non-finite ones are dropped before anything is executed.
"""

from __future__ import annotations

import numpy as np

from veritas_core.verifiers.base import Scores, VerifierBase, VerifierContext, register_verifier
from veritas_core.verifiers.learned import load_scorer

CONTINUOUS = slice(0, 6)  # dx, dy, dz, droll, dpitch, dyaw; index 6 is the gripper command


@register_verifier("robomonkey")
class RoboMonkeyVerifier(VerifierBase):
    proposes = True

    def __init__(self, model: str | None = None, k: int = 16, seed: int = 0, min_std: float = 1e-3) -> None:
        if not model:
            raise ValueError("the robomonkey verifier needs model=<path to a robomonkey-*.pt file>")
        if k < 0:
            raise ValueError(f"robomonkey: k must be >= 0, got {k}")
        self.scorer, self.encoder, self.meta = load_scorer(model)
        self.k, self.rng, self.min_std = int(k), np.random.default_rng(seed), float(min_std)
        self.instruction = ""

    def reset(self, instruction, first_frame, plan, camera, state) -> None:
        self.instruction = instruction

    def propose(self, context: VerifierContext, chunks: np.ndarray) -> np.ndarray:
        """(N + K, H, 7): the samples, then K chunks around their first actions' Gaussian."""
        chunks = np.asarray(chunks, dtype=float)
        if self.k == 0 or len(chunks) < 2:
            return chunks
        first = chunks[:, 0, :]
        # The gripper by majority vote, as RoboMonkey does (the command is absolute in [0, 1], 1 = open)
        closed = first[:, 6] < 0.5
        agreeing = np.flatnonzero(closed == (closed.mean() > 0.5))
        pool = agreeing if len(agreeing) else np.arange(len(chunks))
        mean = first[pool, CONTINUOUS].mean(axis=0)
        std = np.maximum(first[pool, CONTINUOUS].std(axis=0), self.min_std)
        base = pool[np.argmin(np.linalg.norm(first[pool, CONTINUOUS] - mean, axis=1))]
        draws = mean + std * self.rng.standard_normal((self.k, 6))
        proposals = np.repeat(chunks[base][None], self.k, axis=0)
        proposals[:, :, CONTINUOUS] += (draws - chunks[base, 0, CONTINUOUS])[:, None, :]
        proposals = proposals[np.isfinite(proposals).all(axis=(1, 2))]
        return np.concatenate([chunks, proposals], axis=0)

    def score(self, context: VerifierContext, chunks: np.ndarray) -> Scores:
        env = self.encoder.environment_state(context.rgb, self.instruction, np.asarray(context.state[:3]))
        s = np.repeat(np.concatenate([context.state, env])[None], len(chunks), axis=0)
        r = self.scorer.score(s, np.asarray(chunks)[:, 0, :])
        return Scores(np.asarray(r, dtype=float), {"reward": np.round(r, 5).tolist()})
