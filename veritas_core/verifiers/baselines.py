"""Baselines with the verifier interface: `first_sample` (always candidate 0: exactly the unsteered policy, since
the first of N independent samples is distributed as one sample) and `random` (a uniform choice, seeded)."""

from __future__ import annotations

import numpy as np

from veritas_core.verifiers.base import Scores, VerifierBase, VerifierContext, register_verifier


@register_verifier("first_sample")
class FirstSampleVerifier(VerifierBase):
    def score(self, context: VerifierContext, chunks: np.ndarray) -> Scores:
        scores = np.zeros(len(chunks))
        scores[0] = 1.0
        return Scores(scores, {})


@register_verifier("random")
class RandomVerifier(VerifierBase):
    def __init__(self, seed: int = 0) -> None:
        self.seed = seed
        self.rng = np.random.default_rng(seed)

    def score(self, context: VerifierContext, chunks: np.ndarray) -> Scores:
        return Scores(self.rng.random(len(chunks)), {})
