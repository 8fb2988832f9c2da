"""Test-wide setup: the project environment and one torch thread, before any test module imports a heavy library."""

import os

from veritas_core.runtime_env import apply_project_env

# Measured here: on 2 shared cores, torch with 2 threads can be 20x slower than with 1.
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")
apply_project_env()

from flows.shutdown import end_with_signals  # noqa: E402

# A suite stopped by SIGTERM unwinds like one stopped by Ctrl-C: the harness's Prefect server stops with it.
end_with_signals(KeyboardInterrupt)

import pytest  # noqa: E402

# A tiny but real pretraining run, shared by the generator, steering and flow tests: 2 expert demos per task ->
# LeRobot v3 dataset -> lerobot-train (the embedded veritas_flow policy, found as a LeRobot plugin), 4 steps.
TINY = {
    "name": "tiny",
    "sim": {"tasks": ["stack_cube", "carrot_on_plate"]},
    "pretrain": {"demos_per_task": 2, "train_steps": 4, "batch_size": 8, "demo_noise": 0.3, "hidden_dim": 64},
}
# The same demonstrations, LeRobot's diffusion policy: the adapter must round-trip any lerobot-train checkpoint.
# (hidden_dim is veritas_flow's: a diffusion section refuses it.)
TINY_DIFFUSION = {**TINY, "pretrain": {**{k: v for k, v in TINY["pretrain"].items() if k != "hidden_dim"},
                                       "policy": "diffusion"}}  # fmt: skip


@pytest.fixture(scope="session")
def data_root(tmp_path_factory):
    return tmp_path_factory.mktemp("data")


@pytest.fixture(scope="session")
def shared_builds(tmp_path_factory):
    """A folder every pytest-xdist worker of this run sees (the workers' temporary folders share a parent), where
    a session's tiny pretrainings are built once for all workers instead of once per worker: pretrain's
    build_once locks across processes, so the second worker waits for the first and reuses its result."""
    base = tmp_path_factory.getbasetemp()
    return (base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base) / "shared-builds"


def _pretrained_into(config, data_root, shared):
    """`pretrain(config)` built once in `shared`, then its checkpoint and demonstrations copied into this worker's
    `data_root`, where flows and tests find them as built there (the copy is what a rerun would reuse)."""
    import shutil

    from veritas_core.generators.pretrain import pretrain

    built = pretrain(config, workers=0, root=shared)
    for folder in (built.checkpoint.parent, built.dataset):
        local = data_root / folder.relative_to(shared)
        if not local.exists():
            shutil.copytree(folder, local)
    return pretrain(config, workers=0, root=data_root)


@pytest.fixture(scope="session")
def tiny_pretrain(data_root, shared_builds):
    from veritas_core.config import ExperimentConfig

    config = ExperimentConfig.model_validate(TINY)
    return config, data_root, _pretrained_into(config, data_root, shared_builds)


@pytest.fixture(scope="session")
def tiny_diffusion(data_root, shared_builds, tiny_pretrain):
    from veritas_core.config import ExperimentConfig

    config = ExperimentConfig.model_validate(TINY_DIFFUSION)
    return config, data_root, _pretrained_into(config, data_root, shared_builds)


# LeRobot's diffusion policy reading the camera, trained by plain lerobot-train on a video export of a few tiny
# episodes, as a user would train one: no veritas_encoder.json beside it.
CAMERA_DIFFUSION = {"type": "diffusion", "n_obs_steps": "1", "horizon": "16", "n_action_steps": "8",
                    "drop_n_last_frames": "8", "down_dims": "[32,64]", "noise_scheduler_type": "DDIM",
                    "num_inference_steps": "4", "pretrained_backbone_weights": "null"}  # fmt: skip


@pytest.fixture(scope="session")
def tiny_camera_diffusion(data_root, tiny_pretrain):
    """(its pretrained_model folder, the video export it trained on)."""
    from veritas_core.data.export import export_lerobot
    from veritas_core.data.selection import Selection
    from veritas_core.data.store import EpisodeStore
    from veritas_core.generators.features import FeatureEncoder
    from veritas_core.generators.lerobot_train import TrainRun, run_lerobot_train
    from veritas_core.steering.batch import SteerSettings, run_batch
    from veritas_core.steering.specs import collection_episodes

    root = data_root / "camera-source"
    store = EpisodeStore(root / "store")
    settings = SteerSettings(str(tiny_pretrain[2].checkpoint), 2, 4, "first_sample", {}, {"kind": "offline"},
                             meta={"round": 0, "split": "train"})  # fmt: skip
    run_batch(settings, collection_episodes("stack_cube", 1, 800_000) + collection_episodes("carrot_on_plate", 1,
              800_000), store, workers=0)  # fmt: skip
    ids = tuple(sorted(store.episodes().column("episode_id").to_pylist()))
    selection = Selection(f"camera-{len(ids)}", store.version(), "all", {}, ids)
    export = export_lerobot(store, selection, FeatureEncoder.load(tiny_pretrain[2].checkpoint), root, images="video")
    run = TrainRun(export, f"local/{export.name}", root / "train", steps=2, batch_size=2, lr=1e-4, num_workers=0,
                   policy_args=CAMERA_DIFFUSION)  # fmt: skip
    return run_lerobot_train(run, root / "train.log"), export


@pytest.fixture(scope="session")
def harness():
    """One temporary Prefect server (and database) for every flow test."""
    from prefect.testing.utilities import prefect_test_harness

    with prefect_test_harness(server_startup_timeout=90):
        yield
