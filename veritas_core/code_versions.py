"""Declared behaviour versions: what keys the cached results of rollouts, selections, datasets, fine-tunes and
learned verifiers, in place of the text of their sources.

Keyed on source text, every tidy-up (an import moved, a comment, a rename) re-keyed every rollout batch, and with
them every evaluation, learned verifier and fine-tune downstream: a session's refactor of generators/ cost 30
minutes of evaluations run again to the same episodes. So each cached step declares a version here, moved by hand
when what it computes changes, and tests/test_behaviour_versions.py keeps the versions honest: it runs tiny
rollouts, a selection, an export, a fine-tune and the learned verifiers' training and compares fingerprints of
what they computed with those committed for the current versions (tests/behaviour_fingerprints.json). A change that
alters behaviour fails there until its version moves; a change that alters none re-keys nothing. The pretraining's
versions are in generators/pretrain.py, under the same rule (tests/test_recipes.py).

This module imports nothing of the library, so every layer can read it without climbing."""

from __future__ import annotations

import hashlib

# the suite's physics, scenes and success checks; the generators' sampling; the steering loop; the episode log
ROLLOUT_VERSION = 1
PLANNING_VERSION = 1  # planners, prompts and reply repair: part of a batch's version when its verifier reads a plan
POTENTIAL_VERSION = 1  # the privileged lookahead potential: when the verifier or the audit reads it
# a built-in verifier's own version is its class's `version` (VerifierBase.version)

STEP_VERSIONS = {
    "select": 1,  # selection rules over the store (data/selection.py)
    "materialise": 1,  # D_auto's LeRobot export and mix (data/export.py, data/lerobot_io.py, the features)
    "finetune": 1,  # the fine-tune's data view, statistics and lerobot-train arguments (training/finetune.py)
    "learned": 1,  # the audit of a collection and the learned verifiers' training data (analysis/audit.py, ...)
}
MODEL_VERSIONS = {"foresight": 1, "counterfactual": 1, "vgps": 1, "robomonkey": 1}  # a learned verifier's training

# Version 1 of each is named by the source hash its results carried when the versions were declared (2026-12-21),
# so that data roots built before keep their episodes, learned models and lineages; a version moved past 1 is named
# by the versions themselves. (verifier, audit) -> the batch token rollout_code gave then.
FIRST_ROLLOUT_TOKENS = {
    ("counterfactual", False): "cd7416a63d34b0ea", ("counterfactual", True): "ee13283abf03079d",
    ("first_sample", False): "d52e7b48b6d21070", ("first_sample", True): "4a08a5f6f7f980c7",
    ("foresight", False): "dd809bec4d63538b", ("foresight", True): "e218b74668246aab",
    ("heuristic", False): "8c9dd275f7e535d4", ("heuristic", True): "a260c5b4f12b4b3e",
    ("oracle_lookahead", False): "098b468c2b56441c", ("oracle_lookahead", True): "098b468c2b56441c",
    ("random", False): "d52e7b48b6d21070", ("random", True): "4a08a5f6f7f980c7",
    ("robomonkey", False): "037530b32032fe37", ("robomonkey", True): "bbd60935119e9619",
    ("veritas", False): "56ca22fefa4a8955", ("veritas", True): "a8502610501a390d",
    ("vgps", False): "bacf605cfeb7797e", ("vgps", True): "7bd6089337d5ae98",
    ("vlm_constraints", False): "59fa15005faf8b81", ("vlm_constraints", True): "e6805b25e166432d",
}  # fmt: skip
FIRST_STEP_TOKENS = {"rollouts": "eeff5b84909ae399", "select": "a0f77d72594c7c15", "materialise": "470ff82e65b98a15",
                     "finetune": "3d0fb99394e3dd5a", "learned": "e4e47ddddf2b82b0"}  # fmt: skip
# A round's key names the code of the steps it ran; the report's and the scaling study's decide how a round is shown
# and what an experiment computes, not what the round computed, so they enter it fixed at the tokens they had when
# rounds were first keyed, and lineages keyed before keep their keys.
ROUND_KEY_FIXED = {"scaling": "f2040cb00c5790cd", "report": "700d6ee3ff0668a7"}
FIRST_MODEL_TOKENS = {"foresight": "c17c141343b4199c", "counterfactual": "228f15ca135061e0",
                      "vgps": "9ebad6e0c55a1878", "robomonkey": "67763d726247fb39"}  # fmt: skip


def _declared(parts: dict) -> str:
    return hashlib.sha256(repr(sorted(parts.items())).encode()).hexdigest()[:16]


def rollout_token(verifier: str, verifier_version: int, needs_plan: bool, potential: bool, audit: bool) -> str:
    """The code version of a batch steered by a built-in verifier: the rollout version, the verifier's own, the
    planning version when it reads a plan, the potential's when it or the audit reads it."""
    parts = {"rollouts": ROLLOUT_VERSION, "verifier": (verifier, verifier_version)}
    if needs_plan:
        parts["planning"] = PLANNING_VERSION
    if potential:
        parts["potential"] = POTENTIAL_VERSION
    if all(v == 1 for v in (ROLLOUT_VERSION, PLANNING_VERSION, POTENTIAL_VERSION, verifier_version)):
        first = FIRST_ROLLOUT_TOKENS.get((verifier, audit))
        if first is not None:
            return first
    return _declared(parts)


def step_token(step: str) -> str:
    """The code version of a declared step's cached results (tasks/steps.py's cache keys)."""
    version = STEP_VERSIONS[step] if step != "rollouts" else ROLLOUT_VERSION
    return FIRST_STEP_TOKENS[step] if version == 1 else f"{step}-v{version}"


def model_token(kind: str) -> str:
    """The code part of a learned verifier's model id (`<root>/learned/<kind>-<id>.pt`)."""
    version = MODEL_VERSIONS[kind]
    return FIRST_MODEL_TOKENS[kind] if version == 1 else f"{kind}-v{version}"
