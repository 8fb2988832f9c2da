"""Materialisation: a selection of stored episodes becomes a LeRobot v3 dataset (the paper's D_auto, Eq. 4).

The dataset is named by the selection id (`<root>/lerobot/auto-<selection_id>`), built in a hidden staging folder,
finalized (Parquet footers written, stats computed) and renamed into place, so a killed export leaves no dataset
under the final name and a re-run reuses a complete one. Its features are the generator's inputs: proprioception,
and `observation.environment_state` recomputed from the stored camera frames with the encoder saved beside the
checkpoint, so the data matches what that policy reads at run time; actions are the executed ones; the
instruction is each frame's `task`. LeRobot pain points (../shared/ANCHORS.md) made impossible or loud here:
half-written datasets (staging + rename), `create()` on an existing folder (never called on the final name; a
complete dataset is reused, anything else at that name is an error), a format drift (the result is re-opened
with `LeRobotDataset` and its codebase version checked before it is returned).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np

from veritas_core.atomic_io import atomic_write_bytes
from veritas_core.generators.demos import Demo, write_lerobot_dataset
from veritas_core.generators.features import FeatureEncoder
from veritas_core.images import decode_png

LINEAGE_FILE = "veritas_export.json"


class ExportError(RuntimeError):
    pass


def export_lerobot(store, selection, encoder: FeatureEncoder, root: Path, *, repo_prefix: str = "local") -> Path:
    """The LeRobot dataset of `selection` (a `selection.Selection`), built once and reused."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    if not selection.episode_ids:
        raise ExportError(
            f"selection {selection.selection_id} ({selection.rule}) holds no episodes: nothing to train on"
        )
    final = Path(root) / "lerobot" / f"auto-{selection.selection_id}"
    repo_id = f"{repo_prefix}/auto-{selection.selection_id}"
    if (final / "meta" / "info.json").is_file():
        return final
    if final.exists():
        raise ExportError(f"{final} exists but is not a finalized LeRobot dataset; remove it to export again")
    for stale in final.parent.glob(f".{final.name}.*"):  # staging left by a killed export
        shutil.rmtree(stale, ignore_errors=True)
    episodes = {r["episode_id"]: r for r in store.episodes(selection.store_version).to_pylist()}
    steps = store.steps(list(selection.episode_ids), selection.store_version).to_pylist()
    by_episode: dict[str, list[dict]] = {}
    for row in steps:
        by_episode.setdefault(row["episode_id"], []).append(row)
    demos = []
    for episode_id in selection.episode_ids:
        ep, rows = episodes[episode_id], by_episode.get(episode_id, [])
        if len(rows) != ep["length"]:
            raise ExportError(f"episode {episode_id}: {len(rows)} step rows for length {ep['length']}")
        states = np.array([r["state"] for r in rows])
        env_states = np.stack([
            encoder.environment_state(decode_png(r["frame_png"]), ep["instruction"], np.asarray(r["state"][:3]))
            for r in rows
        ])  # fmt: skip
        demos.append(Demo(ep["task"], ep["instruction"], ep["seed"] or 0, states, env_states,
                          np.array([r["action"] for r in rows])))  # fmt: skip
    write_lerobot_dataset(demos, final, repo_id, encoder.dim)
    dataset = LeRobotDataset(repo_id, root=final)
    if dataset.meta.info.codebase_version != "v3.0" or dataset.meta.total_episodes != len(demos):
        shutil.rmtree(final, ignore_errors=True)
        raise ExportError(f"{final} did not read back as the expected LeRobot v3.0 dataset; removed")
    lineage = {
        "selection": selection.to_dict() | {"judged": None},
        "store": str(store.root),
        "encoder": encoder.to_dict(),
    }
    atomic_write_bytes(final / LINEAGE_FILE, json.dumps(lineage, indent=2).encode())
    return final
