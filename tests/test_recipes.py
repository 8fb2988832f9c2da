"""The pretraining keys hold: a pretraining is keyed on its recipe (config, data, declared versions), not on source
text, and these tests keep the declared versions honest. Each builds a tiny recipe and compares fingerprints of
its demonstrations and its weights with those committed in recipe_fingerprints.json for the current versions:

- a change that alters the demonstrations fails until DEMO_RECIPE_VERSION moves,
- a change that alters training (and not the demonstrations) fails until PRETRAIN_RECIPE_VERSION moves,
- a change that alters neither (a refactor, a comment, an inference-only edit) passes and re-keys nothing.

After moving a version, re-record (tests/fingerprints.py) and re-ship the bases
(`veritas pretrain -c configs/<profile>.yaml --ship`)."""

from __future__ import annotations

from pathlib import Path

import fingerprints
import pytest

FINGERPRINTS = Path(__file__).with_name("recipe_fingerprints.json")
# Adam's first steps move every weight by about lr whatever its gradient's size, so float noise that flips the sign
# of a near-zero gradient on another CPU can move one tensor past the tolerance; a change to training moves nearly
# every tensor. Up to this share of the weights' tensors may move.
MAY_MOVE = 0.1


def check(kind: str, version: int, version_name: str, fingerprint: dict[str, float], may_move: float = 0.0) -> None:
    fingerprints.check(FINGERPRINTS, kind, version, version_name, fingerprint, may_move)


def test_the_demonstrations_match_their_recipe_version(tiny_pretrain):
    from veritas_core.generators.pretrain import DEMO_RECIPE_VERSION

    _, _, result = tiny_pretrain
    check("demos-tiny", DEMO_RECIPE_VERSION, "DEMO_RECIPE_VERSION", fingerprints.dataset_fingerprint(result.dataset))


@pytest.mark.parametrize("fixture", ["tiny_pretrain", "tiny_diffusion"])
def test_the_weights_match_their_recipe_version(fixture, request):
    from veritas_core.generators.pretrain import PRETRAIN_RECIPE_VERSION

    _, _, result = request.getfixturevalue(fixture)
    check(f"weights-{fixture}", PRETRAIN_RECIPE_VERSION, "PRETRAIN_RECIPE_VERSION",
          fingerprints.weights_fingerprint(result.checkpoint), MAY_MOVE)  # fmt: skip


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
