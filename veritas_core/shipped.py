"""Base checkpoints committed to the repository, so that a fresh clone's first `make demo` does not spend ten
minutes training what was trained here.

`veritas pretrain -c CONFIG --ship` copies a pretrained checkpoint (weights, metadata) and, when they are small,
its demonstrations (which fine-tuning mixes in) into `checkpoints/pretrain-<id>/`, with every data-root path written as
ROOT_PLACEHOLDER. Pretraining uses a shipped checkpoint only when its id, which hashes every input and every
source file pretraining reads, is the one the current code and config compute; tests/test_shipped.py checks that
the quickstart's is current. This module lives outside generators/ on purpose: how a checkpoint is stored is not
an input of its training, so editing it never re-keys one.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from pathlib import Path

from veritas_core.data.lerobot_io import is_dataset
from veritas_core.generators.base import LINEAGE_FILE, has_weights
from veritas_core.runtime_env import PROJECT_ROOT
from veritas_core.staging import build_once

SHIPPED_DIR = PROJECT_ROOT / "checkpoints"
ROOT_PLACEHOLDER = "${VERITAS_DATA_ROOT}"
PATH_FILES = ("config.json", "train_config.json", LINEAGE_FILE)  # the files that record data-root paths


# Demonstrations with camera frames run to hundreds of MB (the pixel generalist's): those are not committed, and are
# collected again on first use (minutes, deterministic), while the checkpoint (the half hour of training) is.
SHIP_DEMOS_MAX_BYTES = 20 * 2**20


def folder_bytes(folder: Path) -> int:
    return sum(p.stat().st_size for p in Path(folder).rglob("*") if p.is_file())


def shipped_demos(name: str) -> Path | None:
    """The shipped copy of the demonstrations dataset `name` (demos-<id>), whichever shipped checkpoint holds it:
    two profiles that differ only in the model (the generalist and generalist-large) train on one dataset, and
    it is committed once."""
    for folder in sorted(SHIPPED_DIR.glob("pretrain-*")):
        lineage = folder / "pretrained_model" / LINEAGE_FILE
        shipped_name = Path(json.loads(lineage.read_text())["dataset"]).name if lineage.is_file() else None
        if shipped_name == name and is_dataset(folder / "demos"):
            return folder / "demos"
    return None


def ship(checkpoint_folder: Path, root: Path) -> Path:
    """Copy a pretrained `<root>/checkpoints/pretrain-<id>` into SHIPPED_DIR (see the module docstring)."""
    source, dest = Path(checkpoint_folder), SHIPPED_DIR / Path(checkpoint_folder).name
    if not has_weights(source):
        raise FileNotFoundError(f"{source} holds no trained checkpoint to ship")
    prefix = str(Path(root).resolve())
    demos = Path(json.loads((source / "pretrained_model" / LINEAGE_FILE).read_text())["dataset"])

    def build(target: Path) -> None:
        shutil.copytree(source / "pretrained_model", target / "pretrained_model")
        if folder_bytes(demos) <= SHIP_DEMOS_MAX_BYTES and shipped_demos(demos.name) is None:
            shutil.copytree(demos, target / "demos")
        _rewrite_paths(target / "pretrained_model", prefix, ROOT_PLACEHOLDER)

    build_once(dest, build, complete=has_weights)
    return dest


def unpack(shipped: Path, target: Path, root: Path) -> None:
    """A shipped checkpoint as `<root>/checkpoints/pretrain-<id>` (`target`), its paths under this data root."""
    shutil.copytree(shipped / "pretrained_model", target / "pretrained_model")
    _rewrite_paths(target / "pretrained_model", ROOT_PLACEHOLDER, str(Path(root).resolve()))


def _rewrite_paths(model_folder: Path, old: str, new: str) -> None:
    for name in PATH_FILES:
        path = model_folder / name
        if path.is_file():
            path.write_text(path.read_text().replace(old, new))


def install_shipped(final: Path, dataset_root: Path, root: Path, build_demos: Callable[[Path], None]) -> bool:
    """Put the shipped checkpoint named like `final` (and its demonstrations, at `dataset_root`) under the data
    root; False when none is shipped for this id. Demonstrations not shipped (with it or with another shipped
    checkpoint: `shipped_demos`) are collected again (`build_demos`)."""
    shipped = SHIPPED_DIR / Path(final).name
    if not has_weights(shipped):
        return False
    if demos := shipped_demos(Path(dataset_root).name):
        build_once(dataset_root, lambda target: shutil.copytree(demos, target), complete=is_dataset)
    else:
        build_once(dataset_root, build_demos, complete=is_dataset)
    build_once(final, lambda target: unpack(shipped, target, root), complete=has_weights)
    return True
