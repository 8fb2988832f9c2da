"""The Generator protocol: a policy seen as a sampler of N independent action chunks (the paper's Eq. 2).

Shapes: N candidates, H actions per chunk, A = 7 action dims (Bridge layout, see envs/base.py).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

from veritas_core.envs.base import Observation


@dataclass(frozen=True)
class ChunkBatch:
    actions: np.ndarray  # (N, H, A) float64, in the env's action units
    seconds: float  # wall time of the whole batched call, preprocessing included

    @property
    def n(self) -> int:
        return self.actions.shape[0]


class NonFiniteActionError(RuntimeError):
    """The generator produced NaN or inf: such a chunk must never reach the robot."""


@runtime_checkable
class Generator(Protocol):
    chunk_length: int  # H

    def reset(self) -> None:
        """Forget any observation history (start of an episode)."""
        ...

    def sample(self, observation: Observation, instruction: str, n: int, seed: int | None = None) -> ChunkBatch:
        """N independent chunks for one observation, in one batched call; the same seed gives the same chunks."""
        ...


def check_finite(actions: np.ndarray) -> np.ndarray:
    if not np.all(np.isfinite(actions)):
        bad = int((~np.isfinite(actions)).any(axis=(1, 2)).sum())
        raise NonFiniteActionError(f"{bad} of {actions.shape[0]} sampled chunks contain NaN or inf")
    return actions


# Beside every checkpoint this project trains: what it was made from (kind, id, dataset, inputs).
LINEAGE_FILE = "veritas_lineage.json"


def has_weights(checkpoint_folder: Path) -> bool:
    """A published checkpoint folder (`<root>/checkpoints/<id>`) holds its weights."""
    return (Path(checkpoint_folder) / "pretrained_model" / "model.safetensors").is_file()
