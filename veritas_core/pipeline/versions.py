"""Code versions and ids: which sources each step's cached results depend on, a rollout batch's code version by
verifier, and a checkpoint's id."""

from __future__ import annotations

import re
from pathlib import Path

from veritas_core.generators.pretrain import recipe_version
from veritas_core.hashing import content_hash, source_hash

# The sources each step's result depends on: results computed by other code are not reused, while an edit to,
# say, the report leaves the rollouts (the expensive part) cached.
STEP_SOURCES = {
    # plus the planning package when the verifier reads a plan, and the verifier's own module (rollout_code):
    # an edit to one verifier re-runs its batches only
    # (the privileged potential, envs/tabletop/potential.py, only for batches that use it: see rollout_code)
    "rollouts": ("envs", "generators", "perception", "verifiers/base.py", "verifiers/baselines.py", "steering",
                 "data/mcap_log.py", "images.py"),
    "select": ("data/selection.py",),
    "materialise": ("data/export.py", "data/lerobot_io.py", "generators/demos.py", "generators/features.py",
                    "perception"),
    "finetune": ("training/finetune.py", "generators"),
    "learned": ("verifiers/learned.py", "perception", "generators/features.py", "data/export.py",
                "data/lerobot_io.py", "verifiers/foresight.py", "verifiers/counterfactual.py",
                "analysis/audit.py"),
    "scaling": ("training/scaling.py", "data/export.py", "data/lerobot_io.py", "envs", "generators", "perception"),
    "report": ("analysis", "pipeline", "steering/conditions.py", "planning/overlay.py"),
}  # fmt: skip


def code_version(step: str | None = None) -> str:
    """Hash of the sources behind `step` (all of the library when None or not listed)."""
    if step == "pretrain":  # keyed on its declared recipe, not its sources (generators/pretrain.py)
        return recipe_version()
    return source_hash(*STEP_SOURCES[step]) if step in STEP_SOURCES else source_hash(".")


POTENTIAL = "envs/tabletop/potential.py"
# Serves plans over HTTP for the outage cases; no batch imports it, so its edits re-run none.
STAND_IN_ENDPOINT = "planning/stand_in_endpoint.py"


def rollout_code(verifier: str, audit: bool = False) -> str:
    """The code version of a rollout batch steered by `verifier`: the rollout sources, the planning package if it
    reads a plan, the verifier's own module with the sources it declares (`VerifierBase.sources`), and the
    privileged potential when the verifier or the audit reads it."""
    import hashlib
    import inspect

    from veritas_core.hashing import PACKAGE_ROOT
    from veritas_core.verifiers.base import verifier_class

    cls = verifier_class(verifier)
    module = Path(inspect.getsourcefile(cls)).resolve()
    planning = ("planning",) if cls.needs_plan else ()
    potential = (POTENTIAL,) if cls.privileged or audit else ()
    left_out = (POTENTIAL, STAND_IN_ENDPOINT)  # the potential is in `potential` when it counts
    if module.is_relative_to(PACKAGE_ROOT):
        own = (str(module.relative_to(PACKAGE_ROOT)),)
        return source_hash(*STEP_SOURCES["rollouts"], *planning, *potential, *own, *cls.sources, exclude=left_out)
    # a verifier registered from outside the library: its file's bytes version its batches
    outside = hashlib.sha256(module.read_bytes()).hexdigest()[:16]
    return source_hash(*STEP_SOURCES["rollouts"], *planning, *potential, *cls.sources, exclude=left_out) + outside


# The folder names this project gives the checkpoints it builds: a kind and a content hash.
OWN_CHECKPOINT = re.compile(r"^(pretrain|ft)-[0-9a-f]{16}$")


def checkpoint_id(checkpoint: str | Path) -> str:
    """Content-addressed checkpoints live at .../<kind>-<hash>/pretrained_model; anything else is named by a hash
    of its resolved path. (lerobot-train's own layout, .../checkpoints/last/pretrained_model, would otherwise name
    every user's checkpoint "last", and their rollout batches would share one cache key.)"""
    path = Path(checkpoint)
    if path.name == "pretrained_model" and OWN_CHECKPOINT.match(path.parent.name):
        return path.parent.name
    return content_hash(str(path.resolve()))
