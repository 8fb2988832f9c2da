"""Autonomous verified data versus scripted-expert ("human") data at equal trajectory counts (the paper's data
comparison): the datasets each fine-tune reads.

- auto K: the first K verified successes per task of a selection (sorted by layout seed, so a larger K contains a
  smaller one), exported from the store like any D_auto;
- expert K: K scripted-expert demonstrations per task on fresh random layouts (seeds from `EXPERT_SEED_OFFSET`
  past the collection seed, disjoint from the pretraining demonstrations, the collection rounds and evaluation),
  at the pretraining demonstrations' noise.
Both are mixed with pretraining data exactly as the flywheel's fine-tune is (finetune.mix_pretrain_fraction), so
the only difference between "auto K" and "expert K" is where the K trajectories per task came from.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

from veritas_core.config import ExperimentConfig
from veritas_core.data.export import export_lerobot, mix_with_pretraining
from veritas_core.data.lerobot_io import is_dataset, write_dataset
from veritas_core.data.selection import load_selection
from veritas_core.data.store import EpisodeStore
from veritas_core.generators.demos import collect_demos
from veritas_core.generators.features import FeatureEncoder
from veritas_core.hashing import content_hash
from veritas_core.staging import build_once
from veritas_core.training.finetune import pretraining_dataset

EXPERT_SEED_OFFSET = 90_000  # rollout.seed + 90,000: past 9 collection rounds (10,000 layouts each)


def _mixed(config: ExperimentConfig, dataset: Path, checkpoint: str, root: Path) -> Path:
    fraction = config.finetune.mix_pretrain_fraction
    if fraction == 0:
        return dataset
    return mix_with_pretraining(dataset, pretraining_dataset(config, checkpoint), fraction, root, seed=config.seed)


def auto_subsets(config: ExperimentConfig, selection_path: str, checkpoint: str, sizes: list[int],
                 root: Path) -> dict[str, dict]:  # fmt: skip
    """K -> {dataset to train on, episodes per task actually available}."""
    selection, store_root = load_selection(selection_path)
    store = EpisodeStore(store_root)
    rows = [r for r in store.episodes(selection.store_version, frames=False).to_pylist()
            if r["episode_id"] in set(selection.episode_ids)]  # fmt: skip
    encoder = FeatureEncoder.load(checkpoint)
    out = {}
    for k in sizes:
        per_task: dict[str, list[str]] = {}
        for r in sorted(rows, key=lambda r: (r["task"], r["seed"] or 0, r["episode_id"])):
            if len(per_task.setdefault(r["task"], [])) < k:
                per_task[r["task"]].append(r["episode_id"])
        ids = tuple(sorted(i for v in per_task.values() for i in v))
        subset = replace(selection, selection_id=content_hash({"parent": selection.selection_id, "k": k}),
                         filters={**selection.filters, "first_per_task": k}, episode_ids=ids)  # fmt: skip
        if not ids:
            out[str(k)] = {"dataset": None, "per_task": {}}
            continue
        dataset = export_lerobot(store, subset, encoder, Path(root), actions=config.flywheel.action_labels)
        out[str(k)] = {"dataset": str(_mixed(config, dataset, checkpoint, Path(root))), "auto": str(dataset),
                       "per_task": {t: len(v) for t, v in per_task.items()}}  # fmt: skip
    return out


SUBSET_FILE = "veritas_subset.json"  # episodes per task in an expert subset, beside its LeRobot metadata


def expert_subsets(config: ExperimentConfig, checkpoint: str, sizes: list[int], root: Path,
                   workers: int = 0, on_progress=None) -> dict[str, dict]:  # fmt: skip
    """K -> {dataset to train on, episodes per task}: the first K of max(sizes) expert demos per task."""
    encoder = FeatureEncoder.load(checkpoint)
    first_seed = config.rollout.seed + EXPERT_SEED_OFFSET
    collected: dict[str, list] = {}

    def demos() -> dict[str, list]:  # collected once, and only when some subset is not built yet
        if not collected:
            collected.update(collect_demos(config.sim.tasks, max(sizes), config.pretrain.demo_noise, first_seed,
                                           encoder, image_size=config.sim.image_size, workers=workers,
                                           on_progress=on_progress))  # fmt: skip
        return collected

    out = {}
    for k in sizes:
        key = {"tasks": list(config.sim.tasks), "k": k, "seed": first_seed, "noise": config.pretrain.demo_noise,
               "encoder": encoder.to_dict()}  # fmt: skip
        name = f"expert-{content_hash(key)}"
        path = Path(root) / "lerobot" / name

        def build(target: Path, k: int = k, name: str = name) -> None:
            chosen = {task: demos()[task][:k] for task in config.sim.tasks}
            counts = json.dumps({task: len(items) for task, items in chosen.items()}).encode()
            write_dataset(target, [d for items in chosen.values() for d in items], f"local/{name}", encoder.dim,
                          files={SUBSET_FILE: counts})  # fmt: skip

        build_once(path, build, complete=is_dataset)
        if (path / SUBSET_FILE).is_file():
            per_task = json.loads((path / SUBSET_FILE).read_text())
        else:  # built before the counts were written beside it
            per_task = {t: min(k, len(demos()[t])) for t in config.sim.tasks}
        out[str(k)] = {"dataset": str(_mixed(config, path, checkpoint, Path(root))), "expert": str(path),
                       "per_task": per_task}  # fmt: skip
    return out
