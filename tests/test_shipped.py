"""The base checkpoint committed under checkpoints/ is the one `veritas pretrain` makes from this code and config:
its id (a hash of every pretraining input and source file) is current, it carries no machine path, and it loads.
When this fails after an edit to what pretraining reads, re-train and re-ship it:
`veritas pretrain -c configs/quickstart.yaml --ship`, then commit checkpoints/."""

from __future__ import annotations

import json
from pathlib import Path

from veritas_core.config import load_config
from veritas_core.generators.pretrain import LINEAGE_FILE
from veritas_core.shipped import PATH_FILES, ROOT_PLACEHOLDER, SHIPPED_DIR

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def current_id(config_path: Path) -> str:
    from veritas_core.envs.tabletop.env import TabletopEnv
    from veritas_core.generators.features import FeatureEncoder
    from veritas_core.generators.pretrain import pretrain_inputs
    from veritas_core.hashing import content_hash

    config = load_config(config_path)
    camera = TabletopEnv(config.sim.tasks[0], image_size=config.sim.image_size, render=False).camera
    return content_hash(pretrain_inputs(config, FeatureEncoder(camera=camera, kind=config.pretrain.observation)))


def test_the_demo_base_checkpoint_is_shipped_and_current():
    wanted = SHIPPED_DIR / f"pretrain-{current_id(CONFIGS / 'quickstart.yaml')}"
    shipped = sorted(p.name for p in SHIPPED_DIR.glob("pretrain-*"))
    assert (wanted / "pretrained_model" / "model.safetensors").is_file(), (
        f"{wanted.name} is not shipped (found: {shipped or 'none'}): pretraining's inputs or sources changed; run "
        "`veritas pretrain -c configs/quickstart.yaml --ship` and commit checkpoints/"
    )
    lineage = json.loads((wanted / "pretrained_model" / LINEAGE_FILE).read_text())
    assert lineage["kind"] == "pretrain" and lineage["pretrain_id"] == wanted.name.removeprefix("pretrain-")


def test_nothing_stale_or_machine_specific_is_shipped():
    current = {f"pretrain-{current_id(path)}" for path in CONFIGS.glob("*.yaml")}
    for folder in SHIPPED_DIR.glob("pretrain-*"):
        assert folder.name in current, f"{folder} matches no config's current pretraining: remove it"
        for name in PATH_FILES:
            path = folder / "pretrained_model" / name
            if path.is_file():
                text = path.read_text()
                assert "/work/" not in text and "/home/" not in text and "/tmp/" not in text, f"{path}: machine path"


def test_pretraining_on_a_fresh_data_root_uses_the_shipped_checkpoint_and_demos(tmp_path):
    """What a fresh clone's `make demo` does first: no training, no demonstration collection; the checkpoint's
    recorded paths point into this data root, fine-tuning finds the demonstrations to mix in, and it samples."""
    import numpy as np

    from veritas_core.data.lerobot_io import is_dataset
    from veritas_core.envs.tabletop.env import TabletopEnv
    from veritas_core.generators.lerobot_adapter import LeRobotGenerator
    from veritas_core.generators.pretrain import pretrain

    result = pretrain(load_config(CONFIGS / "quickstart.yaml"), workers=0, root=tmp_path)
    assert result.reused and result.seconds < 60
    assert result.checkpoint == tmp_path / "checkpoints" / f"pretrain-{result.pretrain_id}" / "pretrained_model"
    for name in PATH_FILES:
        path = result.checkpoint / name
        if path.is_file():
            assert ROOT_PLACEHOLDER not in path.read_text()
    lineage = json.loads((result.checkpoint / LINEAGE_FILE).read_text())
    assert Path(lineage["dataset"]) == result.dataset and is_dataset(result.dataset)
    env = TabletopEnv("carrot_on_plate")
    try:
        obs = env.reset(layout=0)
        batch = LeRobotGenerator(result.checkpoint).sample(obs, env.instruction, 4, seed=0)
    finally:
        env.close()
    assert batch.actions.shape[0] == 4 and batch.actions.shape[2] == 7 and np.all(np.isfinite(batch.actions))


def test_two_checkpoints_of_one_demonstrations_dataset_ship_it_once(tmp_path, monkeypatch):
    """generalist and generalist-large train on one demonstrations dataset: the second shipped checkpoint commits
    no second copy, and installing it on a fresh data root takes the demonstrations from the first."""
    import veritas_core.shipped as shipped
    from veritas_core.data.lerobot_io import is_dataset

    monkeypatch.setattr(shipped, "SHIPPED_DIR", tmp_path / "shipped")
    root = tmp_path / "root"
    demos = root / "lerobot" / "demos-abc"
    (demos / "meta" / "episodes").mkdir(parents=True)
    (demos / "meta" / "info.json").write_text("{}")
    (demos / "meta" / "episodes" / "file-000.parquet").write_bytes(b"episodes")
    for pretrain_id in ("small", "large"):
        model = root / "checkpoints" / f"pretrain-{pretrain_id}" / "pretrained_model"
        model.mkdir(parents=True)
        (model / "model.safetensors").write_bytes(pretrain_id.encode())
        (model / LINEAGE_FILE).write_text(json.dumps({"kind": "pretrain", "dataset": str(demos)}))
        shipped.ship(model.parent, root)
    first, second = (tmp_path / "shipped" / f"pretrain-{i}" for i in ("small", "large"))
    assert is_dataset(first / "demos") and not (second / "demos").exists()
    assert shipped.shipped_demos("demos-abc") == first / "demos" and shipped.shipped_demos("demos-other") is None

    fresh = tmp_path / "fresh"

    def collect_again(target):
        raise AssertionError("the demonstrations are shipped: nothing is collected")

    final = fresh / "checkpoints" / "pretrain-large"
    assert shipped.install_shipped(final, fresh / "lerobot" / "demos-abc", fresh, collect_again)
    assert is_dataset(fresh / "lerobot" / "demos-abc") and (final / "pretrained_model" / "model.safetensors").is_file()
    recorded = json.loads((final / "pretrained_model" / LINEAGE_FILE).read_text())["dataset"]
    assert recorded == str(fresh.resolve() / "lerobot" / "demos-abc")  # this data root's, not the shipping one's
