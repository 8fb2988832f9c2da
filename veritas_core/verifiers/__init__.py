"""Verifiers behind one interface (`base.Verifier`), by name: veritas, vlm_constraints, heuristic, vgps (a learned
Q, V-GPS style), robomonkey (proposals around the samples ranked by a learned action scorer), first_sample,
random. A new verifier is one module here with `@register_verifier("name")`,
imported below, and one test."""

from veritas_core.verifiers import baselines, constraints, heuristic, robomonkey, veritas, vgps  # noqa: F401 - registration
from veritas_core.verifiers.base import VERIFIER_REGISTRY, make_verifier

__all__ = ["VERIFIER_REGISTRY", "make_verifier"]
