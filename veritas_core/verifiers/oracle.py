"""PRIVILEGED reference: `oracle_lookahead` runs each candidate's executed prefix in a shadow copy of the simulator
(state copied at every decision) and scores the stage potential it reaches (envs/tabletop/potential.py).

It reads simulator state, so it exists in simulation only, is never a default, and the flywheel refuses it as the
verifier that collects training data unless `flywheel.allow_privileged` is set. What it is for: the headroom of
the N candidates (how much a perfect short-horizon judge gains over the plain policy), the denominator of every
deployable verifier's efficiency, and the labels of the audit (`verifier.audit`), which logs its potential of
every candidate beside any verifier's choice without changing it.
"""

from __future__ import annotations

import numpy as np

from veritas_core.envs.tabletop.potential import stage_of
from veritas_core.verifiers.base import Scores, VerifierBase, VerifierContext, register_verifier


@register_verifier("oracle_lookahead")
class OracleLookaheadVerifier(VerifierBase):
    privileged = True

    def __init__(self, horizon: int = 0, stages_only: bool = False) -> None:
        if horizon < 0:
            raise ValueError(f"oracle_lookahead: horizon must be >= 0 (0 = the executed prefix), got {horizon}")
        self.horizon = int(horizon)
        self.stages_only = bool(stages_only)  # a diagnostic: only which stage each candidate reaches counts
        self.lookahead = None

    def bind(self, env) -> None:
        from veritas_core.envs.tabletop.potential import Lookahead  # lazily: registering it must not load MuJoCo

        if self.lookahead is None or self.lookahead.env is not env:
            self.lookahead = Lookahead(env)

    def score(self, context: VerifierContext, chunks: np.ndarray) -> Scores:
        if self.lookahead is None:
            raise RuntimeError("oracle_lookahead is privileged: steering binds it to the simulator before reset")
        horizon = self.horizon or context.exec_horizon or chunks.shape[1]
        values, stages = self.lookahead.potentials(chunks, horizon)
        if self.stages_only:
            values = stage_of(values).astype(float)
        return Scores(values, {"stage": stages, "horizon": horizon})
