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
TINY_DIFFUSION = {**TINY, "pretrain": {**TINY["pretrain"], "policy": "diffusion"}}


@pytest.fixture(scope="session")
def data_root(tmp_path_factory):
    return tmp_path_factory.mktemp("data")


@pytest.fixture(scope="session")
def tiny_pretrain(data_root):
    from veritas_core.config import ExperimentConfig
    from veritas_core.generators.pretrain import pretrain

    config = ExperimentConfig.model_validate(TINY)
    return config, data_root, pretrain(config, workers=0, root=data_root)


@pytest.fixture(scope="session")
def tiny_diffusion(data_root, tiny_pretrain):
    from veritas_core.config import ExperimentConfig
    from veritas_core.generators.pretrain import pretrain

    config = ExperimentConfig.model_validate(TINY_DIFFUSION)
    return config, data_root, pretrain(config, workers=0, root=data_root)


@pytest.fixture(scope="session")
def harness():
    """One temporary Prefect server (and database) for every flow test."""
    from prefect.testing.utilities import prefect_test_harness

    with prefect_test_harness(server_startup_timeout=90):
        yield
