"""Code versions and ids: what keys each step's cached results (a declared version, or sources), a rollout batch's code
version by verifier, and a checkpoint's id."""

from __future__ import annotations

import hashlib
import inspect
from pathlib import Path

from veritas_core import code_versions
from veritas_core.generators.pretrain import recipe_version

# checkpoint_id lives with the other content ids (analysis names checkpoints too); re-exported for the pipeline
from veritas_core.hashing import OWN_CHECKPOINT, PACKAGE_ROOT, checkpoint_id, content_hash, source_hash  # noqa: F401
from veritas_core.verifiers.base import verifier_class

# The steps still keyed on their sources: a report is cheap to render again and must show what the code shows now;
# the scaling study's subsets are an experiment's, rarely re-run. Every other cached step is keyed on a declared
# version (veritas_core/code_versions.py), so that a refactor re-keys nothing.
STEP_SOURCES = {
    "scaling": ("training/scaling.py", "data/export.py", "data/lerobot_io.py", "envs", "generators", "perception"),
    "report": ("analysis", "pipeline", "steering/conditions.py", "planning/overlay.py"),
}  # fmt: skip
DECLARED_STEPS = ("rollouts", *code_versions.STEP_VERSIONS)


def code_version(step: str | None = None) -> str:
    """What keys `step`'s cached results: its declared version, or the hash of its sources where it has none (all
    of the library when `step` is None or not listed: a summary's informational code version)."""
    if step == "pretrain":  # keyed on its declared recipe (generators/pretrain.py)
        return recipe_version()
    if step in DECLARED_STEPS:
        return code_versions.step_token(step)
    return source_hash(*STEP_SOURCES[step]) if step in STEP_SOURCES else source_hash(".")


def rollout_code(verifier: str, audit: bool = False) -> str:
    """The code version of a rollout batch steered by `verifier`: the declared rollout version, the verifier's own
    (`VerifierBase.version`), the planning version if it reads a plan, and the privileged potential's when the
    verifier or the audit reads it (code_versions.rollout_token)."""
    cls = verifier_class(verifier)
    potential = cls.privileged or audit
    module = Path(inspect.getsourcefile(cls)).resolve()
    token = code_versions.rollout_token(verifier, cls.version, cls.needs_plan, potential, audit)
    if module.is_relative_to(PACKAGE_ROOT):
        return token
    # a verifier registered from outside the library declares no version we can trust: its file's bytes version
    # its batches
    return token + hashlib.sha256(module.read_bytes()).hexdigest()[:16]


# The folder names this project gives the checkpoints it builds: a kind and a content hash.
