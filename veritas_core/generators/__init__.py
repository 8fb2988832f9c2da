"""Generators: policies seen as samplers of N action chunks (the Generator protocol in `base`)."""

from __future__ import annotations

from pathlib import Path

from veritas_core.config import ExperimentConfig
from veritas_core.generators.base import ChunkBatch, Generator, NonFiniteActionError

__all__ = ["ChunkBatch", "Generator", "NonFiniteActionError", "resolve_checkpoint"]


def resolve_checkpoint(config: ExperimentConfig, *, workers: int = 2, on_progress=None) -> Path:
    """The checkpoint an experiment samples from: the configured LeRobot checkpoint, or the embedded base policy
    (pretrained on first use, then reused: its folder is named by a hash of its inputs)."""
    if config.generator.kind == "lerobot":
        return Path(config.generator.checkpoint)
    from veritas_core.generators.pretrain import pretrain  # lazily: it imports the suite and the trainer

    return pretrain(config, workers=workers, on_progress=on_progress).checkpoint
