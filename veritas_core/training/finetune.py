"""Behaviour cloning on D_auto (Algorithm 1, Phase 2; the paper's Eq. 5): the real `lerobot-train` from the current
checkpoint on an exported selection, and the lineage that ties the new checkpoint to the rollouts behind it.

Normalisation statistics, deliberately: the fine-tune keeps the **base checkpoint's** statistics. The network's
weights are calibrated to them, and D_auto (successes only, a few dozen episodes) has narrower action ranges:
re-normalising with its statistics would shift every input and output the network has learned before a single
gradient step (LeRobot 0.6.1's lerobot-train does exactly that when given a dataset, replacing the checkpoint's
stats with the dataset's). So training runs on a view of the exported dataset whose meta/stats.json carries the
base statistics for the policy's features; the exported dataset itself is left as it is.
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import numpy as np

from veritas_core.atomic_io import atomic_write_bytes
from veritas_core.data.export import export_record
from veritas_core.envs.tabletop.corpus import CORPUS, phrasings
from veritas_core.generators.demos import GROUNDING_FILE
from veritas_core.generators.features import SCENE_CLASSES
from veritas_core.generators.lerobot_train import TrainRun, resumable_checkpoint, resumed_from, run_lerobot_train
from veritas_core.generators.pretrain import has_weights
from veritas_core.hashing import content_hash
from veritas_core.staging import build_once

LINEAGE_FILE = "veritas_lineage.json"
FLOW_PLUGIN = "veritas_core.generators.flow_policy"
POLICY_FEATURES = ("observation.state", "observation.environment_state", "action")


class FinetuneInputError(ValueError):
    """The checkpoint or dataset given to fine-tuning cannot be used; raised before any work starts."""


def check_inputs(base: Path, dataset: Path) -> None:
    """The base checkpoint loads as a LeRobot policy folder and the dataset is a finalized LeRobot dataset with
    every feature the policy reads and writes, in the policy's shapes: each problem named, with its file."""
    from veritas_core.generators.lerobot_adapter import (  # lazy: it imports torch (import cost)
        CheckpointError,
        check_checkpoint,
    )

    base, dataset = Path(base), Path(dataset)
    try:
        check_checkpoint(base)
    except CheckpointError as exc:
        raise FinetuneInputError(str(exc)) from None
    config_file, info_file = base / "config.json", dataset / "meta" / "info.json"
    if not info_file.is_file():
        raise FinetuneInputError(f"{info_file} is missing: is {dataset} a finalized LeRobot dataset?")
    parsed = {}
    for path in (config_file, info_file):
        try:
            parsed[path] = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            what = "export the dataset" if path == info_file else "copy the checkpoint"
            raise FinetuneInputError(f"{path} is not valid JSON ({exc}); restore it or {what} again") from None
    policy, info = parsed[config_file], parsed[info_file]
    wants = {**policy.get("input_features", {}), **policy.get("output_features", {})}
    has = info.get("features", {})
    for name, feature in wants.items():
        if name.startswith("observation.images"):
            continue  # image policies are checked by LeRobot against the video/image keys it finds
        if name not in has:
            raise FinetuneInputError(f"{dataset.name} has no feature {name!r}, which the {policy.get('type')} "
                                     f"checkpoint {base} reads; its features: {', '.join(sorted(has))}")  # fmt: skip
        if list(has[name].get("shape", [])) != list(feature.get("shape", [])):
            raise FinetuneInputError(f"{dataset.name}'s {name} has shape {list(has[name]['shape'])}, the "
                                     f"checkpoint {base} expects {list(feature['shape'])} (exported with another "
                                     "encoder?)")  # fmt: skip


def checkpoint_stats(checkpoint: Path) -> dict[str, dict[str, list]]:
    """The normaliser statistics saved with a checkpoint's preprocessor, as stats.json-style lists."""
    from safetensors.numpy import load_file

    files = sorted(Path(checkpoint).glob("policy_preprocessor_step_*_normalizer_processor.safetensors"))
    if not files:
        raise FileNotFoundError(f"{checkpoint} has no saved normaliser statistics")
    flat = load_file(str(files[0]))
    stats: dict[str, dict[str, list]] = {}
    for key, value in flat.items():
        feature, _, stat = key.rpartition(".")
        stats.setdefault(feature, {})[stat] = np.asarray(value).tolist()
    return stats


def _finetune_run_class():
    from dataclasses import dataclass

    @dataclass(frozen=True)
    class FinetuneRun(TrainRun):
        """A lerobot-train run from `--policy.path`. LeRobot re-parses the --policy.* arguments against the
        checkpoint's config when a path is given, and rejects --policy.discover_packages_path there; a plugin
        discovery argument under another prefix is honoured and filtered out before parsing. `device`: where it
        trains (pretraining stays on the CPU, TrainRun's)."""

        plugin: str | None = None
        device: str = "cpu"

        def arguments(self) -> list[str]:
            args = [f"--policy.device={self.device}" if a == "--policy.device=cpu" else a for a in super().arguments()]
            return [*args, f"--env.discover_packages_path={self.plugin}"] if self.plugin else args

    return FinetuneRun


def resolve_device(device: str) -> str:
    """`auto`: cuda where torch sees a GPU, else cpu; any other name as given (cpu, cuda, cuda:1, mps). Kept out of
    generators/: an edit there re-keys every rollout batch, and rollouts never train."""
    if device != "auto":
        return device
    import torch

    return "cuda" if torch.cuda.is_available() else "cpu"


def grounding_labels(instructions) -> dict[str, list[int]]:
    """[source slot, target slot] for each of `instructions` that phrases one of the suite's tasks (an evaluation
    task's own instruction or any corpus phrasing), from the task definitions, as pretraining labels its demos.

    Why fine-tuning needs its own: the base checkpoint's labels file holds the corpus's phrasings only, and the
    generalist's corpus rarely uses an evaluation task's own instruction, which is all D_auto holds. Its frames then
    train the slot attention with the flow loss alone, and the grounding the corpus taught erodes round by round
    (the student-collecting rounds: wrong-object endings 3 -> 24 of 200; none on the one task whose instruction
    the corpus file held)."""
    known: dict[str, list[int]] = {}
    for name, spec in CORPUS.items():
        slots = [SCENE_CLASSES.index(spec.source), SCENE_CLASSES.index(spec.target)]
        for text in phrasings(name):
            known.setdefault(text, slots)
    return {text: known[text] for text in instructions if text in known}


def _trains_grounding(config: dict) -> bool:
    """A veritas_flow scene policy (scene_tokens > 0, no image input) with the grounding loss on: the only one
    that reads instruction labels (a pixel policy's are per demonstration frame, not made for D_auto)."""
    return (config.get("type") == "veritas_flow" and bool(config.get("scene_tokens"))
            and not config.get("image_keypoints") and bool(config.get("grounding_loss_weight")))  # fmt: skip


def _write_grounding_labels(config: dict, view: Path) -> Path | None:
    """For a veritas_flow scene checkpoint trained with the grounding loss: the labels of the dataset's own
    instructions written into the view's meta, and their path (None when none were written)."""
    if not _trains_grounding(config):
        return None
    import pyarrow.parquet as pq

    instructions = pq.read_table(view / "meta" / "tasks.parquet").column("task").to_pylist()
    labels = grounding_labels(instructions)
    if not labels:
        return None
    path = view / "meta" / GROUNDING_FILE
    path.write_text(json.dumps(labels, indent=1, sort_keys=True))
    return path


def _grounding_arguments(config: dict, labels: Path | None) -> dict[str, str]:
    """The policy argument that points the grounding loss at `labels`, or switches it off for a pixel policy."""
    if labels is not None:
        return {"grounding_labels_path": str(labels)}
    if config.get("type") == "veritas_flow" and config.get("image_keypoints"):
        # a pixel policy's labels are its demonstrations' frames by index: read on D_auto they would be wrong
        return {"grounding_labels_path": "null"}
    return {}


def lineage_of(checkpoint: Path) -> dict:
    path = Path(checkpoint) / LINEAGE_FILE
    return json.loads(path.read_text()) if path.is_file() else {"kind": "external", "checkpoint": str(checkpoint)}


def finetune(base: Path, dataset: Path, root: Path, *, steps: int, lr: float, batch_size: int, seed: int = 0,
             config_hash: str | None = None, threads: int = 1, device: str = "cpu", ema_decay: float = 0.0,
             on_progress=None, checkpoint_every: int | None = None) -> Path:  # fmt: skip
    """Fine-tune `base` on the exported LeRobot dataset `dataset`; returns the new pretrained_model folder
    (`<root>/checkpoints/ft-<id>/pretrained_model`, reused when the same inputs were trained before).
    `on_progress` gets lerobot-train's steps (see veritas_core.progress); `device` is lerobot-train's (resolved:
    cpu, cuda, ...); `ema_decay` > 0 saves the moving average of the weights (a veritas_flow base only).
    `checkpoint_every`: steps between the checkpoints a killed fine-tune resumes from (None: lerobot_train's
    RESUME_EVERY_STEPS); not part of the id, since resuming reproduces the uninterrupted weights bitwise."""
    FinetuneRun = _finetune_run_class()
    base, dataset = Path(base).resolve(), Path(dataset).resolve()
    if not 0 <= ema_decay < 1:
        raise FinetuneInputError(f"ema_decay must be in [0, 1), got {ema_decay}")
    if ema_decay and (base / "config.json").is_file():
        kind = json.loads((base / "config.json").read_text()).get("type")
        if kind != "veritas_flow":  # the moving average lives in the embedded policy (its `update` hook)
            raise FinetuneInputError(f"finetune.ema_decay is for the embedded veritas_flow policy; {base} is a "
                                     f"{kind!r} checkpoint: set finetune.ema_decay to 0")  # fmt: skip
    check_inputs(base, dataset)
    export = export_record(dataset)
    parent = lineage_of(base)
    parent_id = parent.get("pretrain_id") or parent.get("finetune_id")
    # a checkpoint built here is named by its id, not its path: the same fine-tune on another data root (a copy,
    # a cluster's scratch disk) keeps its id; a checkpoint from elsewhere is named by where it is
    inputs = {"parent": parent_id or str(base), "parent_id": parent_id,
              "dataset": dataset.name, "selection_id": export.get("selection", {}).get("selection_id"),
              "steps": steps, "lr": lr, "batch_size": batch_size, "seed": seed, "stats": "base"}  # fmt: skip
    if device != "cpu":  # another device computes other weights; the CPU's ids stay as they were
        inputs["device"] = device
    base_config = json.loads((base / "config.json").read_text())
    if ema_decay:  # keyed only when set: the fine-tunes made without it keep their ids
        inputs["ema_decay"] = ema_decay
    if _trains_grounding(base_config):  # never reuse a tune made without its data's labels; others keep their ids
        inputs["grounding_labels"] = "dataset instructions"
    finetune_id = content_hash(inputs)
    final = Path(root) / "checkpoints" / f"ft-{finetune_id}"

    def build(target: Path) -> None:
        # build_once's private folder: the dataset view and lerobot-train's output, kept when a build is killed
        # after its first checkpoint, so that the next attempt resumes the training (the view is complete then)
        work = target.parent
        start = time.perf_counter()
        view = work / "dataset"
        if resumable_checkpoint(work / "train") is None:
            shutil.rmtree(view, ignore_errors=True)
            shutil.copytree(dataset, view)
            stats = json.loads((view / "meta" / "stats.json").read_text())
            base_stats = checkpoint_stats(base)
            for feature in POLICY_FEATURES:
                if feature in base_stats:
                    stats[feature] = base_stats[feature]
            (view / "meta" / "stats.json").write_text(json.dumps(stats))
        plugin = FLOW_PLUGIN if base_config.get("type") == "veritas_flow" else None
        labels = _write_grounding_labels(base_config, view)
        policy_args = _grounding_arguments(base_config, labels)
        if ema_decay or base_config.get("ema_decay"):  # said either way: a parent's saved setting is not inherited
            policy_args["ema_decay"] = str(ema_decay)
        # a moving average is swapped into the weights at every save, so its run could not resume from one
        run = FinetuneRun(view, f"local/{dataset.name}", work / "train", steps=steps, batch_size=batch_size, lr=lr,
                          seed=seed, init_from=base, plugin=plugin, device=device, policy_args=policy_args,
                          checkpoint_every=steps if ema_decay else checkpoint_every)  # fmt: skip
        target.mkdir(exist_ok=True)  # a killed attempt's holds its log, which this one appends to
        model = run_lerobot_train(run, target / "train.log", threads=threads, on_progress=on_progress)
        shutil.move(str(model), target / "pretrained_model")
        if labels is not None:  # the view goes with the build: the labels stay beside the weights, where the next
            # round's fine-tune (or a user's lerobot-train from this checkpoint) finds them

            kept = final / "pretrained_model" / GROUNDING_FILE
            shutil.copy(labels, target / "pretrained_model" / GROUNDING_FILE)
            saved = json.loads((target / "pretrained_model" / "config.json").read_text())
            saved["grounding_labels_path"] = str(kept)
            atomic_write_bytes(target / "pretrained_model" / "config.json", json.dumps(saved, indent=4).encode())
        # Beside the tuned checkpoint, wherever the base's was found (beside it, or in the dataset a plain
        # lerobot-train run recorded): the dataset view this one trained on is gone once the build ends.
        from veritas_core.generators.lerobot_adapter import (
            find_encoder,  # lazy: it imports torch (import cost)  # lazy: it imports torch (import cost)
        )

        encoder = find_encoder(base)[0]
        if encoder is not None:
            encoder.save(target / "pretrained_model")
        lineage = {"kind": "finetune", "finetune_id": finetune_id, "parent": str(base), "parent_lineage": parent,
                   "dataset": str(dataset), "dataset_id": dataset.name, "selection": export.get("selection"),
                   "store": export.get("store"), "config_hash": config_hash, "inputs": inputs,
                   "seconds": time.perf_counter() - start, "lerobot_train_args": run.arguments(),
                   "resumed_from_step": resumed_from(target / "train.log")}  # fmt: skip
        atomic_write_bytes(target / "pretrained_model" / LINEAGE_FILE, json.dumps(lineage, indent=2).encode())

    build_once(final, build, complete=has_weights, resumable=True)
    return final / "pretrained_model"


def interpolate(parent: Path, tuned: Path, weight: float, root: Path) -> Path:
    """A checkpoint whose weights are (1 - weight) x `parent`'s + weight x `tuned`'s (weight-space ensembling,
    WiSE-FT, Wortsman et al. 2022): regularisation toward the parent after the fact, with no retraining. A fine-tune
    on a few verified successes can win on layouts like them and lose on the rest (the specialist: +13.5 on the
    fixed layouts, -9.6 on random ones); the interpolation keeps part of each. `tuned` must be a fine-tune of
    `parent` (the same architecture; its normaliser statistics are the parent's, fine-tuning keeps them). Published
    as `<root>/checkpoints/ft-<id>/pretrained_model`, a fine-tune of `parent` in the lineage chain."""
    parent, tuned = Path(parent).resolve(), Path(tuned).resolve()
    if not 0 < weight <= 1:
        raise ValueError(f"the fine-tune's weight must be in (0, 1], got {weight}")
    if weight == 1:
        return tuned

    def mix(a: dict, b: dict) -> dict:
        return {k: ((1 - weight) * a[k] + weight * b[k]).to(b[k].dtype) if b[k].is_floating_point() else b[k]
                for k in b}  # fmt: skip

    inputs = {"interpolate": weight, "fine_tune": lineage_of(tuned).get("finetune_id") or str(tuned)}
    return _publish_weight_mix(parent, [parent, tuned], tuned, mix, inputs, {"interpolated_from": str(tuned)}, root,
                               f"{tuned} is not a fine-tune of {parent}")  # fmt: skip


def average(parent: Path, tuned: list[Path], root: Path) -> Path:
    """A checkpoint whose weights are the mean of several fine-tunes of `parent` (a uniform model soup, Wortsman
    et al. 2022): fine-tunes of one parent on one dataset that differ only in their training seed land in one
    basin, and their mean is about as good as their best and moves less by chance than any of them (one seed moved
    the generalist's round 1 by 3 points). Published as `<root>/checkpoints/ft-<id>/pretrained_model`, a fine-tune
    of `parent` whose lineage names every member."""
    parent, members = Path(parent).resolve(), [Path(t).resolve() for t in tuned]
    if len(members) < 2:
        raise ValueError(f"averaging needs two fine-tunes or more, got {len(members)}")
    lineages = [lineage_of(m) for m in members]
    pairs = list(zip(members, lineages, strict=True))
    strangers = [str(m) for m, lin in pairs if Path(lin.get("parent", "")).resolve() != parent]
    if strangers:
        raise ValueError(f"not fine-tunes of {parent}: {', '.join(strangers)}")

    def mix(*weights: dict) -> dict:
        first = weights[0]
        return {k: (sum(w[k].double() for w in weights) / len(weights)).to(first[k].dtype)
                if first[k].is_floating_point() else first[k] for k in first}  # fmt: skip

    inputs = {"average": sorted(lin.get("finetune_id") or str(m) for m, lin in pairs)}
    # the members share their recipe but the seed: the first's files and inputs, with every member's id
    return _publish_weight_mix(parent, members, members[0], mix, inputs, {"averaged_from": [str(m) for m in members]},
                               root, ", ".join(map(str, members)))  # fmt: skip


def _publish_weight_mix(parent: Path, sources: list[Path], template: Path, mix, inputs: dict, provenance: dict,
                        root: Path, who: str) -> Path:  # fmt: skip
    """What interpolate and average share: `mix` of the sources' weights, published once under the content id of
    `inputs` and the parent's id as a fine-tune of `parent`, its other files and its lineage (steps, lr, ...: the
    chain says how it was made) `template`'s, with `inputs` and `provenance` added. `who` names the sources
    in the error their weights' names or shapes differing raise."""
    from safetensors.torch import load_file, save_file  # lazily: torch (import cost)

    parent_lineage, of = lineage_of(parent), lineage_of(template)
    parent_id = parent_lineage.get("pretrain_id") or parent_lineage.get("finetune_id") or str(parent)
    inputs = {**inputs, "parent": parent_id}
    finetune_id = content_hash(inputs)
    final = Path(root) / "checkpoints" / f"ft-{finetune_id}"

    def build(target: Path) -> None:
        weights = [load_file(str(p / "model.safetensors")) for p in sources]
        first = weights[0]
        if any(w.keys() != first.keys() or any(w[k].shape != first[k].shape for k in first) for w in weights):
            raise ValueError(f"{who}: their weights differ in names or shapes")
        shutil.copytree(template, target / "pretrained_model", ignore=shutil.ignore_patterns("model.safetensors"))
        save_file(mix(*weights), str(target / "pretrained_model" / "model.safetensors"))
        lineage = {
            **of,
            "kind": "finetune",
            "finetune_id": finetune_id,
            "parent": str(parent),
            "parent_lineage": parent_lineage,
            "inputs": {**of.get("inputs", {}), **inputs},
            **provenance,
        }
        atomic_write_bytes(target / "pretrained_model" / LINEAGE_FILE, json.dumps(lineage, indent=2).encode())

    build_once(final, build, complete=has_weights)
    return final / "pretrained_model"


def lineage_chain(checkpoint: Path) -> list[dict]:
    """From `checkpoint` back to its pretraining: one entry per checkpoint, newest first."""
    chain, current = [], lineage_of(checkpoint)
    while True:
        if current.get("kind") == "finetune":
            selection = current.get("selection") or {}
            chain.append({"kind": "finetune", "id": current["finetune_id"], "dataset": current["dataset"],
                          "selection_id": selection.get("selection_id"), "rule": selection.get("rule"),
                          "store": current.get("store"), "store_version": selection.get("store_version"),
                          "episodes": len(selection.get("episode_ids", [])), "config_hash": current.get("config_hash"),
                          "steps": current["inputs"].get("steps"), "lr": current["inputs"].get("lr")}
                         | ({"interpolate": current["inputs"]["interpolate"]} if "interpolate" in current["inputs"]
                            else {}))  # fmt: skip
            current = current.get("parent_lineage") or {}
            continue
        if current.get("kind") == "pretrain":
            chain.append({"kind": "pretrain", "id": current["pretrain_id"], "dataset": current.get("dataset")})
        elif current:
            chain.append(current)
        return chain


def pretraining_dataset(config, checkpoint: str | Path) -> Path:
    """The data to mix into a fine-tune: the configured dataset (finetune.mix_dataset), else the demonstrations at
    the root of the checkpoint's lineage (the embedded base)."""
    if config.finetune.mix_dataset is not None:
        return Path(config.finetune.mix_dataset)
    root = lineage_chain(Path(checkpoint))[-1]
    if root.get("kind") != "pretrain" or not root.get("dataset"):
        raise ValueError(f"{checkpoint} was not pretrained here: set finetune.mix_dataset to mix pretraining data")
    return Path(root["dataset"])
