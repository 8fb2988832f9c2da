"""Pretraining of the embedded base policy, all with real parts:
scripted-expert demonstrations -> a LeRobot v3 dataset -> the real `lerobot-train` -> a checkpoint.

The checkpoint lives at `<data root>/checkpoints/pretrain-<id>/pretrained_model`, where <id> is a content hash of
everything that determines its weights (the pretrain and sim settings, the seed, the feature encoder, the
demonstrations' id and the declared recipe versions below), so the same inputs reuse it and different inputs never
collide. Training runs
in a staging folder that is renamed into place only when complete.
"""

from __future__ import annotations

import io
import json
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from veritas_core.atomic_io import atomic_write_bytes
from veritas_core.config import ExperimentConfig, FlowPretrainConfig
from veritas_core.data.lerobot_io import is_dataset, write_dataset
from veritas_core.envs.tabletop.env import TabletopEnv
from veritas_core.generators.base import LINEAGE_FILE, has_weights
from veritas_core.generators.demos import GROUNDING_FILE, GROUNDING_PX_FILE, collect_demos
from veritas_core.generators.features import FeatureEncoder
from veritas_core.generators.lerobot_train import TrainRun, run_lerobot_train
from veritas_core.hashing import content_hash
from veritas_core.images import decode_png
from veritas_core.progress import OnProgress
from veritas_core.runtime_env import data_root
from veritas_core.staging import build_once


@dataclass(frozen=True)
class PretrainResult:
    checkpoint: Path  # the pretrained_model folder
    dataset: Path
    pretrain_id: str
    reused: bool
    seconds: float


# What a pretraining is keyed on: what determines its weights (the recipe's config, its data, a declared recipe
# version), not the text of the sources. Keyed on source text, every tidy-up under generators/ re-keyed each base
# policy and cost a 25-40 minute re-pretraining to re-ship bitwise the same weights. The versions move by hand, and
# tests/test_recipes.py keeps them honest: it builds a tiny recipe and compares the demonstrations' and the
# weights' fingerprints with the ones committed for these versions, so a change that alters either fails until
# its version moves (and the fingerprint is re-recorded), and a change that alters neither re-keys nothing.
DEMO_RECIPE_VERSION = 1  # scripted experts, the suite's physics and scenes, features, the dataset writer
PRETRAIN_RECIPE_VERSION = 1  # the policies' modeling code, lerobot-train's arguments, the training loop


def demo_inputs(config: ExperimentConfig, encoder: FeatureEncoder) -> dict:
    """What determines the demonstration dataset: a training-only change (steps, lr) reuses the same demos."""
    p = config.pretrain
    return {
        "demos_per_task": p.demos_per_task, "demo_noise": p.demo_noise, "demo_seed": p.demo_seed,
        "tasks": list(config.sim.tasks), "image_size": config.sim.image_size, "encoder": encoder.to_dict(),
        "demo_recipe": DEMO_RECIPE_VERSION,
    } | ({"corpus": p.corpus.model_dump(mode="json")} if p.corpus else {})  # fmt: skip


def pretrain_inputs(config: ExperimentConfig, encoder: FeatureEncoder) -> dict:
    return {
        "pretrain": config.pretrain.key_record(),
        "tasks": list(config.sim.tasks),
        "image_size": config.sim.image_size,
        "chunk_length": config.generator.chunk_length,
        "seed": config.seed,
        "encoder": encoder.to_dict(),
        "demos": content_hash(demo_inputs(config, encoder)),
        "recipe": PRETRAIN_RECIPE_VERSION,
    }


def recipe_version() -> str:
    """The pretrain step's code version, for the Prefect task's cache key (pipeline/versions.py)."""
    return f"demos-v{DEMO_RECIPE_VERSION}-train-v{PRETRAIN_RECIPE_VERSION}"


FLOW_PLUGIN = "veritas_core.generators.flow_policy"


def policy_arguments(config: ExperimentConfig, encoder: FeatureEncoder) -> dict[str, str]:
    """--policy.<key>=<value> for lerobot-train, by policy type and what the encoder gives it."""
    p = config.pretrain
    warmup = str(min(500, p.train_steps // 10))
    if isinstance(p, FlowPretrainConfig):
        return (
            {
                "type": "veritas_flow",
                "discover_packages_path": FLOW_PLUGIN,
                "chunk_size": str(config.generator.chunk_length),
                "n_action_steps": str(config.generator.chunk_length),
                "hidden_dim": str(p.hidden_dim),
                "num_layers": str(p.num_layers),
                "noise_draws_per_sample": str(p.flow_draws_per_sample),
                "num_inference_steps": str(p.inference_steps),
                "scheduler_warmup_steps": warmup,
            }
            | encoder.policy_arguments()
            | ({"image_shift_px": str(p.image_shift_px)} if encoder.reads_frames else {})
        )
    camera = {}
    if encoder.reads_frames:
        # No hub weights: a ResNet-18 from scratch, with group norm (batch statistics of 16-32 frames from a
        # few episodes are a poor normaliser, and LeRobot's own from-scratch recipe swaps it in).
        resize = p.image_resize
        camera = {"resize_shape": f"[{resize},{resize}]", "crop_ratio": str(p.image_crop_ratio),
                  "crop_is_random": "true", "use_group_norm": "true", "vision_backbone": "resnet18"}  # fmt: skip
    return camera | {
        "type": "diffusion",
        "n_obs_steps": "1",
        "horizon": str(p.horizon),
        "n_action_steps": str(config.generator.chunk_length),
        "drop_n_last_frames": str(p.horizon - config.generator.chunk_length),
        "down_dims": "[" + ",".join(map(str, p.down_dims)) + "]",
        "noise_scheduler_type": "DDIM",
        "num_inference_steps": str(p.inference_steps),
        "pretrained_backbone_weights": "null",
        "scheduler_warmup_steps": warmup,
    }


def grounding_arguments(dataset_root: Path) -> dict[str, str]:
    """The demonstrations' labels for veritas_flow's grounding loss, when the dataset has them: the slots of each
    instruction (scene input) or the named objects' image positions per frame (pixel input)."""
    for name in (GROUNDING_FILE, GROUNDING_PX_FILE):
        labels = Path(dataset_root) / "meta" / name
        if labels.is_file():
            return {"grounding_labels_path": str(labels.resolve())}
    return {}


def pretrain(config: ExperimentConfig, *, workers: int = 2, root: Path | None = None,
             on_progress: OnProgress | None = None) -> PretrainResult:  # fmt: skip
    """The embedded base policy for `config`: demonstrations -> LeRobot dataset -> lerobot-train, each built once
    (named by a hash of its inputs) and reused; `on_progress` sees the demonstrations and the training steps."""
    start = time.perf_counter()
    root = Path(root or config.runtime.data_root or data_root())
    camera = TabletopEnv(config.sim.tasks[0], image_size=config.sim.image_size, render=False).camera
    encoder = FeatureEncoder(camera=camera, kind=config.pretrain.observation)
    inputs = pretrain_inputs(config, encoder)
    pretrain_id = content_hash(inputs)
    final = root / "checkpoints" / f"pretrain-{pretrain_id}"
    demos_id = content_hash(demo_inputs(config, encoder))
    dataset_root = root / "lerobot" / f"demos-{demos_id}"

    def build_demos(target: Path) -> None:
        corpus = config.pretrain.corpus
        wanted = corpus.demo_counts(config.sim.tasks) if corpus else config.sim.tasks
        demos = collect_demos(
            wanted, config.pretrain.demos_per_task, config.pretrain.demo_noise, config.pretrain.demo_seed, encoder,
            image_size=config.sim.image_size, workers=workers, styled=bool(corpus and corpus.styles),
            phrased=bool(corpus and corpus.phrasings), on_progress=on_progress,
        )  # fmt: skip
        ordered = [demo for task in demos for demo in demos[task]]
        files = {}
        if ordered and all(demo.grounding is not None for demo in ordered):
            labels = {demo.instruction: list(demo.grounding) for demo in ordered}
            files[f"meta/{GROUNDING_FILE}"] = json.dumps(labels, indent=1, sort_keys=True).encode()
        if ordered and all(demo.grounding_px is not None for demo in ordered):
            buffer = io.BytesIO()
            np.save(buffer, np.concatenate([demo.grounding_px for demo in ordered]).astype(np.float32))
            files[f"meta/{GROUNDING_PX_FILE}"] = buffer.getvalue()
        # A policy that reads pixels trains on the frames, as PNG inside the Parquet files: one read costs about
        # 2 ms there against 10 ms (median, 70 ms at the third quartile) from MP4 (results/bench/export.json).
        frames = [[decode_png(f) for f in demo.frames_png] for demo in ordered] if encoder.reads_frames else None
        write_dataset(target, ordered, f"local/demos-{demos_id}", encoder.dim, files=files, frames=frames,
                      mode="image" if frames else "none")  # fmt: skip

    def build_checkpoint(target: Path) -> None:
        # build_once's private folder, kept across a kill: lerobot-train's output (its last checkpoint, which the
        # next attempt goes on from) stays out of the final one
        work = target.parent
        run = TrainRun(
            dataset_root=dataset_root,
            repo_id=f"local/demos-{demos_id}",
            output_dir=work / "train",
            steps=config.pretrain.train_steps,
            batch_size=config.pretrain.batch_size,
            lr=config.pretrain.lr,
            seed=config.seed,
            # the grounding labels train veritas_flow's heat maps: LeRobot's diffusion has no such loss
            policy_args=policy_arguments(config, encoder)
            | (grounding_arguments(dataset_root) if config.pretrain.policy == "veritas_flow" else {}),
        )
        target.mkdir(exist_ok=True)  # a killed attempt's holds its log; its checkpoint is resumed from
        model = run_lerobot_train(run, target / "train.log", threads=config.runtime.torch_threads,
                                  on_progress=on_progress)  # fmt: skip
        shutil.move(str(model), target / "pretrained_model")
        encoder.save(target / "pretrained_model")
        lineage = {"kind": "pretrain", "pretrain_id": pretrain_id, "dataset": str(dataset_root), "inputs": inputs,
                   "lerobot_train_args": run.arguments()}  # fmt: skip
        atomic_write_bytes(target / "pretrained_model" / LINEAGE_FILE, json.dumps(lineage, indent=2).encode())

    if has_weights(final):
        return PretrainResult(final / "pretrained_model", dataset_root, pretrain_id, True, time.perf_counter() - start)
    from veritas_core.shipped import install_shipped  # not in generators/: how checkpoints ship never re-keys one

    if install_shipped(final, dataset_root, root, build_demos):  # trained here before and committed
        return PretrainResult(final / "pretrained_model", dataset_root, pretrain_id, True, time.perf_counter() - start)
    build_once(dataset_root, build_demos, complete=is_dataset)
    built = build_once(final, build_checkpoint, complete=has_weights, resumable=True)
    return PretrainResult(final / "pretrained_model", dataset_root, pretrain_id, not built, time.perf_counter() - start)
