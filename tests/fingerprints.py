"""Fingerprints of what a declared version computes, and the check that keeps each version honest: a change that
alters what it computes fails until the version moves (and the fingerprint is re-recorded), a change that alters
nothing passes. Used by test_recipes.py (pretraining) and test_behaviour_versions.py (the other cached steps).

Re-record after moving a version: `VERITAS_RECORD_FINGERPRINTS=1 make test PYTEST_ARGS=tests/<the test file>`."""

from __future__ import annotations

import json
import os
import zlib
from pathlib import Path

import numpy as np

# Float noise between machines of one kind is about 1e-7 of a weight; the smallest training change measured here
# (one step's update at lr 1e-4) moves a tensor's projection by about 1e-4.
TOLERANCE = 1e-5


def projection(name: str, values) -> float:
    """A tensor's signed random projection, scaled by 1/sqrt(size): a change to any part of it moves it, float noise
    barely does. The signs are seeded by the tensor's name, so they are the same on every machine."""
    flat = np.asarray(values, dtype=np.float64).ravel()
    signs = np.random.default_rng(zlib.crc32(name.encode())).integers(0, 2, flat.size) * 2 - 1
    return float(signs @ flat / np.sqrt(max(flat.size, 1)))


def weights_fingerprint(checkpoint: Path) -> dict[str, float]:
    from safetensors.numpy import load_file

    tensors = load_file(str(Path(checkpoint) / "model.safetensors"))
    return {name: round(projection(name, t), 8) for name, t in sorted(tensors.items())}


def dataset_fingerprint(dataset: Path, columns=("action", "observation.state", "observation.environment_state")):
    """A LeRobot dataset's frame count and a projection of each numeric column."""
    import pyarrow.parquet as pq

    table = pq.read_table(sorted((Path(dataset) / "data").rglob("*.parquet")))
    out = {"frames": float(table.num_rows)}
    for column in columns:
        if column in table.column_names:
            out[column] = round(projection(column, np.stack(table.column(column).to_numpy(zero_copy_only=False))), 8)
    return out


def check(file: Path, kind: str, version, version_name: str, fingerprint: dict[str, float],
          may_move: float = 0.0) -> None:  # fmt: skip
    """`fingerprint` against the one recorded in `file` for `kind` at `version` (a number or a record of several);
    up to `may_move` of its entries may move past the tolerance."""
    recorded = json.loads(file.read_text()) if file.is_file() else {}
    if os.environ.get("VERITAS_RECORD_FINGERPRINTS"):
        recorded[kind] = {"version": version, "fingerprint": fingerprint}
        file.write_text(json.dumps(recorded, indent=1, sort_keys=True) + "\n")
        return
    assert kind in recorded, f"no fingerprint recorded for {kind}: record one (see tests/fingerprints.py)"
    entry = recorded[kind]
    assert entry["version"] == version, (
        f"{version_name} is {version} but the fingerprint of {kind} was recorded at {entry['version']}: re-record it "
        "(see tests/fingerprints.py)"
    )
    assert set(entry["fingerprint"]) == set(fingerprint), f"{kind}: other entries than recorded"
    moved = {k: (entry["fingerprint"][k], v) for k, v in fingerprint.items()
             if abs(entry["fingerprint"][k] - v) > TOLERANCE * max(1.0, abs(v))}  # fmt: skip
    assert len(moved) <= may_move * len(fingerprint), (
        f"{kind} changed at {version_name} = {version} ({len(moved)} of {len(fingerprint)}, recorded -> now, e.g. "
        f"{dict(list(moved.items())[:3])}): this change alters what it computes, so move {version_name} (every "
        "result it keys is computed again), or undo what altered it"
    )
