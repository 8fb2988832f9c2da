"""The pretraining keys hold: a pretraining is keyed on its recipe (config, data, declared versions), not on source
text, and these tests keep the declared versions honest. Each builds a tiny recipe and compares fingerprints of
its demonstrations and its weights with those committed in recipe_fingerprints.json for the current versions:

- a change that alters the demonstrations fails until DEMO_RECIPE_VERSION moves,
- a change that alters training (and not the demonstrations) fails until PRETRAIN_RECIPE_VERSION moves,
- a change that alters neither (a refactor, a comment, an inference-only edit) passes and re-keys nothing.

After moving a version, re-record with `VERITAS_RECORD_FINGERPRINTS=1 make test PYTEST_ARGS=tests/test_recipes.py`
and re-ship the bases (`veritas pretrain -c configs/<profile>.yaml --ship`)."""

from __future__ import annotations

import json
import os
import zlib
from pathlib import Path

import numpy as np
import pytest

FINGERPRINTS = Path(__file__).with_name("recipe_fingerprints.json")
# Float noise between machines of one kind is about 1e-7 of a weight; the smallest training change measured here
# (one step's update at lr 1e-4) moves a tensor's projection by about 1e-4.
TOLERANCE = 1e-5
# Adam's first steps move every weight by about lr whatever its gradient's size, so float noise that flips the sign
# of a near-zero gradient on another CPU can move one tensor past the tolerance; a change to training moves nearly
# every tensor. Up to this share of the weights' tensors may move.
MAY_MOVE = 0.1


def projection(name: str, values: np.ndarray) -> float:
    """A tensor's signed random projection, scaled by 1/sqrt(size): a change to any part of it moves it, float noise
    barely does. The signs are seeded by the tensor's name, so they are the same on every machine."""
    flat = np.asarray(values, dtype=np.float64).ravel()
    signs = np.random.default_rng(zlib.crc32(name.encode())).integers(0, 2, flat.size) * 2 - 1
    return float(signs @ flat / np.sqrt(max(flat.size, 1)))


def weights_fingerprint(checkpoint: Path) -> dict[str, float]:
    from safetensors.numpy import load_file

    tensors = load_file(str(Path(checkpoint) / "model.safetensors"))
    return {name: round(projection(name, t), 8) for name, t in sorted(tensors.items())}


def demos_fingerprint(dataset: Path) -> dict[str, float]:
    import pyarrow.parquet as pq

    table = pq.read_table(sorted((Path(dataset) / "data").rglob("*.parquet")))
    out = {"frames": float(table.num_rows)}
    for column in ("action", "observation.state", "observation.environment_state"):
        if column in table.column_names:
            out[column] = round(projection(column, np.stack(table.column(column).to_numpy(zero_copy_only=False))), 8)
    return out


def check(kind: str, version: int, version_name: str, fingerprint: dict[str, float], may_move: float = 0.0) -> None:
    recorded = json.loads(FINGERPRINTS.read_text()) if FINGERPRINTS.is_file() else {}
    if os.environ.get("VERITAS_RECORD_FINGERPRINTS"):
        recorded[kind] = {"version": version, "fingerprint": fingerprint}
        FINGERPRINTS.write_text(json.dumps(recorded, indent=1, sort_keys=True) + "\n")
        return
    assert kind in recorded, f"no fingerprint recorded for {kind}: record one (see this module's docstring)"
    entry = recorded[kind]
    assert entry["version"] == version, (
        f"{version_name} is {version} but the fingerprint of {kind} was recorded at {entry['version']}: re-record it "
        "(see this module's docstring)"
    )
    assert set(entry["fingerprint"]) == set(fingerprint), f"{kind}: other tensors or columns than recorded"
    moved = {k: (entry["fingerprint"][k], v) for k, v in fingerprint.items()
             if abs(entry["fingerprint"][k] - v) > TOLERANCE * max(1.0, abs(v))}  # fmt: skip
    assert len(moved) <= may_move * len(fingerprint), (
        f"{kind} changed at {version_name} = {version} ({len(moved)} of {len(fingerprint)}, recorded -> now, e.g. "
        f"{dict(list(moved.items())[:3])}): "
        f"this change alters what the recipe builds, so move {version_name} (every base it keys is pretrained again "
        "and re-shipped), or undo what altered it"
    )


def test_the_demonstrations_match_their_recipe_version(tiny_pretrain):
    from veritas_core.generators.pretrain import DEMO_RECIPE_VERSION

    _, _, result = tiny_pretrain
    check("demos-tiny", DEMO_RECIPE_VERSION, "DEMO_RECIPE_VERSION", demos_fingerprint(result.dataset))


@pytest.mark.parametrize("fixture", ["tiny_pretrain", "tiny_diffusion"])
def test_the_weights_match_their_recipe_version(fixture, request):
    from veritas_core.generators.pretrain import PRETRAIN_RECIPE_VERSION

    _, _, result = request.getfixturevalue(fixture)
    check(f"weights-{fixture}", PRETRAIN_RECIPE_VERSION, "PRETRAIN_RECIPE_VERSION",
          weights_fingerprint(result.checkpoint), MAY_MOVE)  # fmt: skip


def test_a_pretraining_id_reads_no_source_text(monkeypatch):
    """What keeps a refactor of generators/ from re-keying the shipped bases: their ids are computed without
    reading a line of source (source_hash is made to fail here), so the quickstart's is still the shipped one."""
    import veritas_core.hashing as hashing
    from veritas_core.config import load_config
    from veritas_core.envs.tabletop.env import TabletopEnv
    from veritas_core.generators.features import FeatureEncoder
    from veritas_core.generators.pretrain import pretrain_inputs
    from veritas_core.pipeline import versions
    from veritas_core.shipped import SHIPPED_DIR

    def no_source(*args, **kwargs):
        raise AssertionError("a pretraining key read source text")

    monkeypatch.setattr(hashing, "source_hash", no_source)
    monkeypatch.setattr(versions, "source_hash", no_source)
    config = load_config(Path(__file__).resolve().parents[1] / "configs" / "quickstart.yaml")
    camera = TabletopEnv(config.sim.tasks[0], image_size=config.sim.image_size, render=False).camera
    encoder = FeatureEncoder(camera=camera, kind=config.pretrain.observation)
    pretrain_id = hashing.content_hash(pretrain_inputs(config, encoder))
    assert versions.code_version("pretrain").startswith("demos-v")
    assert (SHIPPED_DIR / f"pretrain-{pretrain_id}" / "pretrained_model" / "model.safetensors").is_file()
