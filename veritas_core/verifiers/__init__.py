"""Verifiers behind one interface (`base.Verifier`), by name: veritas, vlm_constraints, heuristic, foresight (a
learned object-centric forecast of each candidate's outcome), counterfactual (a student of the lookahead's outcome
of every candidate: learned on simulator labels, no simulator state at run time), vgps (a learned Q, V-GPS style),
robomonkey (proposals around the samples ranked by a learned action scorer), first_sample, random, and the
PRIVILEGED reference oracle_lookahead. A new verifier is one module here with `@register_verifier("name")`,
imported below, and the registry-wide contract test (tests/test_verifiers.py) covers it."""

from veritas_core.verifiers import (  # noqa: F401 - registration
    baselines,
    constraints,
    counterfactual,
    foresight,
    heuristic,
    oracle,
    robomonkey,
    veritas,
    vgps,
)
from veritas_core.verifiers.base import VERIFIER_REGISTRY, make_verifier

__all__ = ["VERIFIER_REGISTRY", "make_verifier"]
