"""V-GPS-style learned verifier: rank candidates by a Q(s, a) learned offline with IQL on store episodes
(veritas_core/verifiers/learned.py), scoring each candidate chunk by its first action, as V-GPS does.

`beta = 0`: argmax of Q. `beta > 0`: a sample from softmax(Q / beta), drawn with the Gumbel-max trick (argmax of
Q / beta + Gumbel noise is distributed as that softmax), so steering's argmax rule stays the only selection rule.
"""

from __future__ import annotations

import numpy as np

from veritas_core.verifiers.base import Scores, VerifierBase, VerifierContext, register_verifier
from veritas_core.verifiers.learned import load_model


@register_verifier("vgps")
class VGPSVerifier(VerifierBase):
    def __init__(self, model: str | None = None, beta: float = 0.0, seed: int = 0) -> None:
        if not model:
            raise ValueError("the vgps verifier needs model=<path to a vgps-*.pt file> (verifiers/learned.py)")
        if beta < 0:
            raise ValueError(f"vgps: beta must be >= 0, got {beta}")
        self.q, self.encoder, self.meta = load_model(model)
        self.beta, self.rng = float(beta), np.random.default_rng(seed)
        self.instruction = ""

    def reset(self, instruction, first_frame, plan, camera, state) -> None:
        self.instruction = instruction

    def score(self, context: VerifierContext, chunks: np.ndarray) -> Scores:
        env = self.encoder.environment_state(context.rgb, self.instruction, np.asarray(context.state[:3]))
        s = np.concatenate([context.state, env])
        q = self.q.q(np.repeat(s[None], len(chunks), axis=0), np.asarray(chunks)[:, 0, :])
        scores = q if self.beta == 0 else q / self.beta + self.rng.gumbel(size=len(q))
        return Scores(np.asarray(scores, dtype=float), {"q": q.round(5).tolist()})
