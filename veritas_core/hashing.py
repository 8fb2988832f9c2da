"""Content ids: the same inputs give the same id, so an artefact named by its id can be reused safely."""

from __future__ import annotations

import hashlib
import json
import re
from pathlib import Path
from typing import Any

PACKAGE_ROOT = Path(__file__).resolve().parent
# A checkpoint this project wrote: its folder is named by its kind and its content id.
OWN_CHECKPOINT = re.compile(r"^(pretrain|ft)-[0-9a-f]{16}$")


def content_hash(payload: Any, length: int = 16) -> str:
    """sha256 of the canonical JSON of `payload` (sorted keys; tuples as lists; Paths as strings)."""
    canonical = json.dumps(payload, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(canonical.encode()).hexdigest()[:length]


def source_hash(*subpackages: str, exclude: tuple[str, ...] = ()) -> str:
    """Hash of the Python sources of `veritas_core` subpackages or files (e.g. "envs", "generators/demos.py"):
    the code version of an artefact. Files in `exclude` are left out of a subpackage (not when named themselves).
    Changing how demonstrations are made must not silently reuse a checkpoint trained on the old ones."""
    digest = hashlib.sha256()
    for sub in sorted(set(subpackages)):
        target = PACKAGE_ROOT / sub
        if not target.exists():  # a stale name would silently drop out of every hash that lists it
            raise FileNotFoundError(f"source_hash: veritas_core/{sub} does not exist")
        paths = (
            [target]
            if target.is_file()
            else [p for p in sorted(target.rglob("*.py")) if str(p.relative_to(PACKAGE_ROOT)) not in exclude]
        )
        for path in paths:
            digest.update(str(path.relative_to(PACKAGE_ROOT)).encode())
            digest.update(path.read_bytes())
    return digest.hexdigest()[:16]


def checkpoint_id(checkpoint: str | Path) -> str:
    """Content-addressed checkpoints live at .../<kind>-<hash>/pretrained_model; anything else is named by a hash
    of its resolved path. (lerobot-train's own layout, .../checkpoints/last/pretrained_model, would otherwise name
    every user's checkpoint "last", and their rollout batches would share one cache key.)"""
    path = Path(checkpoint)
    if path.name == "pretrained_model" and OWN_CHECKPOINT.match(path.parent.name):
        return path.parent.name
    return content_hash(str(path.resolve()))
