"""The generator: features, demonstrations -> LeRobot dataset -> lerobot-train -> adapter sampling N chunks."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from conftest import TINY, TINY_DIFFUSION

from veritas_core.config import ExperimentConfig
from veritas_core.data.lerobot_io import is_dataset
from veritas_core.envs.tabletop.env import TabletopEnv
from veritas_core.envs.tabletop.tasks import TASKS
from veritas_core.generators.base import NonFiniteActionError, check_finite
from veritas_core.generators.features import FeatureEncoder
from veritas_core.generators.lerobot_adapter import CheckpointError, LeRobotGenerator, check_checkpoint
from veritas_core.steering.specs import chunk_spread, collection_episodes, evaluation_episodes


@pytest.fixture(scope="module")
def generator(tiny_pretrain):
    return LeRobotGenerator(tiny_pretrain[2].checkpoint)


@pytest.fixture(scope="module")
def observation():
    env = TabletopEnv("stack_cube")
    yield env, env.reset(layout=0)
    env.close()


def test_instruction_embeddings_are_deterministic_and_keep_the_tasks_apart(observation):
    encoder = FeatureEncoder(camera=observation[0].camera)
    vectors = np.stack([encoder.instruction_embedding(t.instruction) for t in TASKS.values()])
    np.testing.assert_allclose(np.linalg.norm(vectors, axis=1), 1.0)
    cosine = vectors @ vectors.T
    assert np.all(cosine[~np.eye(4, dtype=bool)] < 0.9)
    np.testing.assert_array_equal(vectors[0], encoder.instruction_embedding("PUT the spoon, on the towel!"))


def test_object_features_come_from_the_image(observation, tmp_path):
    env, obs = observation
    encoder = FeatureEncoder(camera=env.camera)
    state = encoder.environment_state(obs.rgb, env.instruction, obs.ee_pos)
    assert state.shape == (encoder.dim,) and state.dtype == np.float32
    per_object = state[encoder.instruction_dim :].reshape(2, 5)
    assert np.all(per_object[:, 0] == 1.0)  # the source and the target, both visible at reset
    # relative table-plane positions: the back-projected detections land within 2 cm of the true objects
    for name, row in zip(("green_cube", "yellow_cube"), per_object, strict=True):
        truth = (obs.object_poses[name][:2] - obs.ee_pos[:2]) * 5.0
        assert np.linalg.norm(row[1:3] - truth) / 5.0 < 0.02, name
    reloaded = FeatureEncoder.load(encoder.save(tmp_path).parent)
    np.testing.assert_array_equal(reloaded.environment_state(obs.rgb, env.instruction, obs.ee_pos), state)
    blank = encoder.environment_state(np.zeros_like(obs.rgb), env.instruction, obs.ee_pos)
    assert np.all(blank[encoder.instruction_dim :] == 0)  # nothing seen, nothing reported
    with pytest.raises(ValueError, match="render=True"):
        encoder.environment_state(None, env.instruction, obs.ee_pos)
    from veritas_core.perception.grounding import GroundingError

    with pytest.raises(GroundingError, match="names 0 known object"):
        encoder.environment_state(obs.rgb, "dance", obs.ee_pos)


def test_detector_finds_objects_where_the_camera_model_projects_them(observation):
    from veritas_core.perception.color_detector import detect_objects

    env, obs = observation
    detections = detect_objects(obs.rgb)
    errors = [
        np.linalg.norm(d.centroid - env.camera.project(obs.object_poses[name][:3])[0]) for name, d in detections.items()
    ]
    assert all(d.visible for d in detections.values())
    assert np.median(errors) < 2.0, errors


def test_pretraining_writes_a_real_lerobot_dataset(tiny_pretrain):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    _, _, result = tiny_pretrain
    dataset = LeRobotDataset(f"local/{result.dataset.name}", root=result.dataset)
    assert dataset.meta.info.codebase_version == "v3.0"
    assert dataset.meta.total_episodes == 4
    assert set(dataset.meta.tasks.index) == {TASKS["stack_cube"].instruction, TASKS["carrot_on_plate"].instruction}
    frame = dataset[0]
    assert frame["observation.state"].shape == (7,) and frame["action"].shape == (7,)
    assert frame["observation.environment_state"].shape == (26,)


def test_checkpoint_is_content_addressed_with_lineage_and_reused(tiny_pretrain):
    from veritas_core.generators.pretrain import pretrain

    config, root, result = tiny_pretrain
    assert result.checkpoint.parent.name == f"pretrain-{result.pretrain_id}"
    for name in ("model.safetensors", "config.json", "veritas_encoder.json", "veritas_lineage.json"):
        assert (result.checkpoint / name).is_file(), name
    lineage = json.loads((result.checkpoint / "veritas_lineage.json").read_text())
    # the dataset it trained on, by its content id (the suite builds it once for all workers and copies it)
    assert lineage["pretrain_id"] == result.pretrain_id and Path(lineage["dataset"]).name == result.dataset.name
    assert is_dataset(Path(lineage["dataset"]))
    again = pretrain(config, workers=0, root=root)
    assert again.reused and again.checkpoint == result.checkpoint
    other = ExperimentConfig.model_validate({**TINY, "seed": 1})
    longer = ExperimentConfig.model_validate({**TINY, "pretrain": {**TINY["pretrain"], "train_steps": 5}})
    from veritas_core.generators.pretrain import pretrain_inputs
    from veritas_core.hashing import content_hash

    encoder = FeatureEncoder.load(result.checkpoint)
    assert content_hash(pretrain_inputs(config, encoder)) == result.pretrain_id
    assert content_hash(pretrain_inputs(other, encoder)) != result.pretrain_id
    assert content_hash(pretrain_inputs(longer, encoder)) != result.pretrain_id
    from veritas_core.generators.pretrain import demo_inputs

    # a training-only change keeps the demonstrations: same dataset
    assert content_hash(demo_inputs(longer, encoder)) == content_hash(demo_inputs(config, encoder))
    assert not list(root.glob("checkpoints/.*.staging"))  # no staging folder left behind


def test_embedded_policy_is_a_lerobot_plugin_policy(tiny_pretrain):
    from lerobot.policies.factory import get_policy_class

    import veritas_core.generators.flow_policy  # noqa: F401

    config = json.loads((tiny_pretrain[2].checkpoint / "config.json").read_text())
    assert config["type"] == "veritas_flow"
    assert get_policy_class("veritas_flow").__name__ == "VeritasFlowPolicy"


def test_adapter_round_trips_a_diffusion_checkpoint(tiny_diffusion, observation):
    env, obs = observation
    g = LeRobotGenerator(tiny_diffusion[2].checkpoint)
    assert g.config.type == "diffusion" and 1e6 < g.parameter_count < 5e6
    batch = g.sample(obs, env.instruction, 4, seed=1)
    assert batch.actions.shape == (4, 8, 7) and len({row.tobytes() for row in batch.actions}) == 4
    g.reset()
    np.testing.assert_array_equal(g.sample(obs, env.instruction, 4, seed=1).actions, batch.actions)


def test_a_pixel_policy_pretrains_on_the_frames_and_samples_n_chunks_in_one_call(data_root, observation):
    """pretrain.observation: pixels: the demos carry the camera (PNG in the Parquet files), veritas_flow reads it
    through its convolutional keypoint encoder (no detector), and N candidates of a decision encode the frame once
    with the same result as N encodings."""
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from veritas_core.data.lerobot_io import IMAGE_KEY
    from veritas_core.generators.pretrain import pretrain

    config = ExperimentConfig.model_validate({**TINY, "pretrain": {**TINY["pretrain"], "observation": "pixels"}})
    result = pretrain(config, workers=0, root=data_root)
    dataset = LeRobotDataset(f"local/{result.dataset.name}", root=result.dataset)
    assert dataset.meta.features[IMAGE_KEY]["dtype"] == "image"
    frame = dataset[0]
    assert frame[IMAGE_KEY].shape == (3, 128, 128) and 0 <= float(frame[IMAGE_KEY].min()) < 1.0
    env_state = frame["observation.environment_state"]
    assert env_state.shape == (14,)  # the instruction's word ids, then the hand's pixel
    assert 0 < env_state[:12].max() < 256 and env_state[12:].abs().max() <= 1.0
    assert FeatureEncoder.load(result.checkpoint).kind == "pixels"
    # the training-only image positions of each frame's named objects, in LeRobot's frame order, read by the loss
    from veritas_core.generators.demos import GROUNDING_PX_FILE

    located = np.load(result.dataset / "meta" / GROUNDING_PX_FILE)
    assert located.shape == (dataset.meta.total_frames, 6) and located[:, [0, 3]].mean() > 0.9
    assert np.abs(located[:, [1, 2, 4, 5]]).max() <= 1.0
    assert "grounding_loss:" in (result.checkpoint.parent / "train.log").read_text()
    g = LeRobotGenerator(result.checkpoint)
    assert g.config.image_keypoints == 16 and g.policy.pixels is not None and g.policy.scene is None
    env, obs = observation
    batch = g.sample(obs, env.instruction, 4, seed=2)
    assert batch.actions.shape == (4, 8, 7) and len({row.tobytes() for row in batch.actions}) == 4
    np.testing.assert_allclose(g.sample(obs, env.instruction, 1, seed=2).actions[0], batch.actions[0], atol=1e-6)
    image = torch.rand(3, 3, 128, 128)
    words = torch.tensor(FeatureEncoder.word_ids(env.instruction), dtype=torch.float32)
    env_state = torch.cat([words, torch.tensor([0.1, -0.2])]).expand(3, -1)
    state = torch.zeros(3, 7)
    pixels = g.policy.pixels
    shared, where = pixels(state, env_state, image[:1].expand(3, -1, -1, -1))
    single, single_where = pixels(state[:1], env_state[:1], image[:1])
    torch.testing.assert_close(shared, single.expand(3, -1))
    torch.testing.assert_close(where, single_where.expand(3, -1, -1))
    assert where.shape == (3, 2, 2) and where.abs().max() <= 1.0
    assert not torch.equal(pixels(state, env_state, image)[0][0], pixels(state, env_state, image)[0][1])
    # fine-tuned as the flywheel tunes it (on frames; the grounding loss off, its labels being the demonstrations'
    # frames by index) into a checkpoint that samples
    from veritas_core.training.finetune import finetune

    tuned = finetune(result.checkpoint, result.dataset, data_root, steps=2, lr=1e-4, batch_size=4)
    assert json.loads((tuned / "config.json").read_text())["grounding_labels_path"] is None
    assert LeRobotGenerator(tuned).sample(obs, env.instruction, 2, seed=0).actions.shape == (2, 8, 7)


def test_lerobots_diffusion_pretrains_on_the_camera_and_is_steered(data_root, observation):
    """pretrain.policy: diffusion with observation: pixels: LeRobot's own policy, its ResNet from scratch on the
    frames (resized, cropped), trained by lerobot-train on the pixel demos (the same ones veritas_flow reads);
    sampled N at once (row 0 the single sample) and steered through a whole episode by the batch runner."""
    from veritas_core.data.store import EpisodeStore
    from veritas_core.generators.pretrain import pretrain
    from veritas_core.steering.batch import SteerSettings, run_batch

    tiny = {**TINY_DIFFUSION["pretrain"], "observation": "pixels", "train_steps": 3, "batch_size": 4}
    config = ExperimentConfig.model_validate({**TINY, "pretrain": tiny})
    result = pretrain(config, workers=0, root=data_root)
    saved = json.loads((result.checkpoint / "config.json").read_text())
    assert saved["type"] == "diffusion" and saved["pretrained_backbone_weights"] is None
    assert saved["input_features"]["observation.images.front"]["type"] == "VISUAL"
    assert saved["resize_shape"] == [96, 96] and saved["crop_shape"] == [88, 88] and saved["use_group_norm"]
    assert "grounding" not in (result.checkpoint.parent / "train.log").read_text()  # veritas_flow's loss only
    g = LeRobotGenerator(result.checkpoint)
    env, obs = observation
    batch = g.sample(obs, env.instruction, 4, seed=2)
    assert batch.actions.shape == (4, 8, 7) and len({row.tobytes() for row in batch.actions}) == 4
    g.reset()
    np.testing.assert_allclose(g.sample(obs, env.instruction, 1, seed=2).actions[0], batch.actions[0], atol=1e-5)
    assert g._encodes_once()  # the frame goes through the ResNet once for the N candidates, as N tiles would
    g.reset()
    g.encode_once = False
    np.testing.assert_allclose(g.sample(obs, env.instruction, 4, seed=2).actions, batch.actions, atol=1e-5)
    store = EpisodeStore(data_root / "diffusion-steered")
    settings = SteerSettings(str(result.checkpoint), 2, 4, "veritas", {}, {"kind": "offline"},
                             meta={"round": 0, "split": "train"})  # fmt: skip
    run_batch(settings, collection_episodes("stack_cube", 1, 900_000), store, workers=0)
    episode = store.episodes().to_pylist()[0]
    assert episode["length"] > 0 and episode["task"] == "stack_cube"
    decisions = store.steps([episode["episode_id"]]).to_pylist()
    assert len(decisions) == episode["length"]


def test_the_pixel_policy_the_labels_and_the_hand_share_one_pixel_convention():
    """The heat maps' soft-argmax positions, the detector's labels (demos._where) and the hand's pixel must mean
    the same point, or the loss teaches an offset and the hand-relative positions steer beside the object."""
    import torch

    from veritas_core.envs.tabletop.env import TabletopEnv
    from veritas_core.generators.demos import _where
    from veritas_core.generators.flow_policy.modeling_veritas_flow import _cell_centres

    # a 4-pixel cell of a 128-pixel frame is centred on pixel 1.5, as a detection of pixels 0..3 would be
    torch.testing.assert_close(_cell_centres(32, 128, torch.device("cpu"))[[0, -1]],
                               torch.tensor([1.5 / 127 * 2 - 1, 125.5 / 127 * 2 - 1]))  # fmt: skip
    env = TabletopEnv("carrot_on_plate", image_size=128)
    obs = env.reset(seed=3)
    seen = _where(obs.rgb, env.task.source, env.task.target)
    source = obs.object_poses[env.task.source][:3]  # privileged, to place the test's hand
    encoder = FeatureEncoder(camera=env.camera, kind="pixels")
    hand = encoder.hand_pixel(np.array([source[0], source[1], 0.25]))  # the hand high above the source
    assert seen[0] == 1.0 and np.abs(hand - seen[1:3]).max() * 63.5 < 2.5  # within 2.5 px
    env.close()
    # a glimpse centred on a found position has that pixel at the middle of its window
    from lerobot.configs.types import FeatureType, PolicyFeature

    from veritas_core.generators.flow_policy.configuration_veritas_flow import VeritasFlowConfig
    from veritas_core.generators.flow_policy.modeling_veritas_flow import GLIMPSE, VeritasFlowPolicy

    config = VeritasFlowConfig(scene_tokens=12, image_keypoints=4, chunk_size=4, n_action_steps=4)
    config.input_features = {"observation.state": PolicyFeature(FeatureType.STATE, (7,)),
                             "observation.environment_state": PolicyFeature(FeatureType.ENV, (14,)),
                             "observation.images.front": PolicyFeature(FeatureType.VISUAL, (3, 128, 128))}  # fmt: skip
    config.output_features = {"action": PolicyFeature(FeatureType.ACTION, (7,))}
    pixels = VeritasFlowPolicy(config).pixels
    windows = []
    pixels.glimpse.register_forward_pre_hook(lambda _, args: windows.append(args[0]))
    image = torch.zeros(1, 3, 128, 128)
    image[0, :, 70, 40] = 1.0  # row 70, column 40
    pixels.glimpses(image, torch.tensor([[[40 / 127 * 2 - 1, 70 / 127 * 2 - 1], [0.0, 0.0]]]))
    lit = (windows[0][0, 0] > 0).nonzero().tolist()
    middle = [GLIMPSE // 2 - 1, GLIMPSE // 2]
    assert lit == [[r, c] for r in middle for c in middle]  # the pixel sits between the four middle samples


def test_shift_augmentation_moves_frame_hand_and_labels_together_in_training_only(tmp_path):
    """A bright pixel under the hand stays under the hand after the training-time shift, the grounding labels
    move by the same amount, and sampling (eval mode) sees the frame as rendered."""
    import torch
    from lerobot.configs.types import FeatureType, PolicyFeature

    from veritas_core.generators.flow_policy.configuration_veritas_flow import VeritasFlowConfig
    from veritas_core.generators.flow_policy.modeling_veritas_flow import VeritasFlowPolicy

    config = VeritasFlowConfig(scene_tokens=12, image_keypoints=4, chunk_size=4, n_action_steps=4, image_shift_px=4)
    config.input_features = {"observation.state": PolicyFeature(FeatureType.STATE, (7,)),
                             "observation.environment_state": PolicyFeature(FeatureType.ENV, (14,)),
                             "observation.images.front": PolicyFeature(FeatureType.VISUAL, (3, 128, 128))}  # fmt: skip
    config.output_features = {"action": PolicyFeature(FeatureType.ACTION, (4,))}
    policy = VeritasFlowPolicy(config)
    torch.manual_seed(0)
    b = 64
    image = torch.zeros(b, 3, 128, 128)
    rows, cols = torch.randint(10, 118, (b,)), torch.randint(10, 118, (b,))
    image[torch.arange(b), :, rows, cols] = 1.0
    env = torch.zeros(b, 14)
    env[:, 12], env[:, 13] = cols / 127 * 2 - 1, rows / 127 * 2 - 1  # the hand's (u, v) on the lit pixel
    batch = {"observation.images.front": image, "observation.environment_state": env}
    policy.train()
    moved, offset = policy.shifted(batch)
    lit = moved["observation.images.front"][:, 0].flatten(1).argmax(-1)
    hand = moved["observation.environment_state"][:, 12:14]
    np.testing.assert_allclose(torch.stack([lit % 128, lit // 128], -1).float() / 127 * 2 - 1, hand, atol=1e-5)
    pixels = (offset * 127 / 2).round()
    assert pixels.abs().max() <= 4 and len({tuple(p) for p in pixels.tolist()}) > 20  # each frame its own draw
    assert torch.equal(batch["observation.images.front"], image)  # the caller's batch is not written
    policy.eval()
    same, none = policy.shifted(batch)
    assert same is batch and none is None
    with pytest.raises(ValueError, match="image_shift_px"):
        VeritasFlowConfig(scene_tokens=12, image_keypoints=4, image_shift_px=-1)


def test_adapter_samples_n_distinct_chunks_reproducibly(generator, observation):
    env, obs = observation
    assert generator.chunk_length == 8 and generator.config.type == "veritas_flow"
    batch = generator.sample(obs, env.instruction, 5, seed=3)
    assert batch.actions.shape == (5, 8, 7) and batch.seconds > 0
    assert np.all(np.isfinite(batch.actions))
    assert len({row.tobytes() for row in batch.actions}) == 5  # independent samples differ
    generator.reset()
    np.testing.assert_array_equal(generator.sample(obs, env.instruction, 5, seed=3).actions, batch.actions)
    generator.reset()
    assert not np.allclose(generator.sample(obs, env.instruction, 5, seed=4).actions, batch.actions)
    generator.reset()
    # row 0 of N draws is the single draw (same noise; float32 kernels differ by batch size at 1e-7): the
    # first-sample rule over N samples is the plain policy
    single = generator.sample(obs, env.instruction, 1, seed=3).actions[0]
    np.testing.assert_allclose(single, batch.actions[0], rtol=1e-4, atol=1e-6)


def test_noise_scale_is_the_diversity_knob(tiny_pretrain, observation):
    env, obs = observation
    spreads = []
    for scale in (0.2, 1.0):
        g = LeRobotGenerator(tiny_pretrain[2].checkpoint, noise_scale=scale)
        spreads.append(chunk_spread(g.sample(obs, env.instruction, 16, seed=0).actions)[0])
    assert spreads[0] < spreads[1]
    with pytest.raises(ValueError, match="noise_scale"):
        LeRobotGenerator(tiny_pretrain[2].checkpoint, noise_scale=0)


def test_missing_or_corrupt_checkpoints_name_the_file(tiny_pretrain, tmp_path):
    with pytest.raises(CheckpointError, match="not found"):
        check_checkpoint(tmp_path / "nope")
    broken = tmp_path / "broken"
    shutil.copytree(tiny_pretrain[2].checkpoint, broken)
    (broken / "model.safetensors").write_bytes(b"not a safetensors file")
    with pytest.raises(CheckpointError, match=r"broken/model\.safetensors is not a readable safetensors"):
        LeRobotGenerator(broken)
    (broken / "config.json").unlink()
    with pytest.raises(CheckpointError, match=r"has no config\.json"):
        LeRobotGenerator(broken)


def test_non_finite_chunks_never_pass():
    chunks = np.zeros((3, 8, 7))
    chunks[1, 2, 0] = np.nan
    with pytest.raises(NonFiniteActionError, match="1 of 3"):
        check_finite(chunks)


def test_chunk_spread_measures_endpoints_and_gripper_disagreement():
    chunks = np.zeros((4, 8, 7))
    chunks[:, :, 0] = np.array([0.0, 0.0, 0.01, 0.01])[:, None]  # endpoints at x = 0, 0, 8, 8 cm
    chunks[:, :, 6] = 1.0
    chunks[0, 3, 6] = 0.0  # one of four closes the gripper
    rms, disagree = chunk_spread(chunks)
    assert rms == pytest.approx(0.04) and disagree == pytest.approx(0.25)


def test_evaluation_episodes_are_fixed_layouts_then_disjoint_random_seeds():
    specs = evaluation_episodes("stack_cube", 30, first_seed=1_000_000)
    assert [s.layout for s in specs[:24]] == list(range(24))
    assert [s.seed for s in specs[24:]] == list(range(1_000_000, 1_000_006))
    assert len({s.sample_seed for s in specs}) == 30


def test_spread_runs_the_plain_policy_through_the_batch_runner_with_the_base_seeds(tiny_pretrain, tmp_path):
    """One seed rule: `veritas spread` executes the first of its N draws, which is the `base` condition's own
    chunk (same layout, same seed): its episodes are the plain policy's (up to float rounding, which later steps
    can amplify); the spread comes from the candidates the store kept."""
    import json as _json

    from conftest import TINY
    from typer.testing import CliRunner

    from flows.cli import app
    from veritas_core.config import ExperimentConfig
    from veritas_core.data.store import EpisodeStore, batch_rows
    from veritas_core.pipeline.flywheel import rollout_report

    config = tmp_path / "tiny.yaml"
    config.write_text(_json.dumps({**TINY, "sim": {"tasks": ["stack_cube"]}, "runtime": {"data_root": str(tmp_path)}}))
    ckpt = str(tiny_pretrain[2].checkpoint)
    args = ["spread", "-c", str(config), "--checkpoint", ckpt, "--episodes", "1", "--n-samples", "3", "--workers", "0",
            "--json"]  # fmt: skip
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    report = _json.loads(result.stdout)
    entry = report["tasks"]["stack_cube"]
    assert entry["trials"] == 1 and entry["endpoint_spread_cm_median"] > 0 and report["n"] == 3
    again = CliRunner().invoke(app, args)  # the same batch: resumed from the store, nothing re-run
    assert again.exit_code == 0 and _json.loads(again.stdout)["ran"] == 0

    experiment = ExperimentConfig.model_validate(
        _json.loads(config.read_text()) | {"evaluate": {"episodes_per_task": 1}}
    )
    base = rollout_report(experiment, ckpt, purpose="eval", condition="base", root=tmp_path, workers=0)
    store = EpisodeStore(tmp_path / "store")
    plain, drawn = (batch_rows(store, [r["batches"]["stack_cube"]])[0] for r in (base, report))
    assert plain["sample_seed"] == drawn["sample_seed"] and plain["n"] == 1 and drawn["n"] == 3
    actions = [store.steps([row["episode_id"]], columns=["action"]).column("action").to_pylist()
               for row in (plain, drawn)]  # fmt: skip
    # the same draw, up to float rounding of a batch of 3 against a batch of 1 (a few 1e-9)
    first = min(len(actions[0]), len(actions[1]), experiment.steer.exec_horizon)
    np.testing.assert_allclose(actions[0][:first], actions[1][:first], atol=1e-5)


def test_bench_generator_reports_latency_and_ratio(tiny_pretrain):
    from typer.testing import CliRunner

    from flows.cli import app

    args = ["bench", "generator", "--checkpoint", str(tiny_pretrain[2].checkpoint), "--rounds", "2", "--json"]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout)
    assert set(report["latency"]) == {"n_1", "n_8", "n_32"}
    assert report["ratio_n8_over_n1"] == pytest.approx(
        report["latency"]["n_8"]["median_ms"] / report["latency"]["n_1"]["median_ms"]
    )


def test_bench_verifier_measures_each_verifier_against_a_generator_call(tiny_pretrain):
    from typer.testing import CliRunner

    from flows.cli import app

    args = ["bench", "verifier", "--checkpoint", str(tiny_pretrain[2].checkpoint), "--rounds", "2", "--json"]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout)
    over_call = report["ratios"]["n8_over_generator_n8"]
    assert over_call["veritas"] == pytest.approx(
        report["all_at_n8"]["veritas"]["median_ms"] / report["generator_n8"]["median_ms"]
    )


def test_rollout_command_reports_success_with_intervals_and_spread(tiny_pretrain, tmp_path):
    from typer.testing import CliRunner

    from flows.cli import app

    config = tmp_path / "tiny.yaml"
    config.write_text(json.dumps({**TINY, "runtime": {"data_root": str(tmp_path)}}))  # JSON is YAML
    args = ["spread", "-c", str(config), "--checkpoint", str(tiny_pretrain[2].checkpoint), "--episodes", "1",
            "--n-samples", "3", "--workers", "0", "--json"]  # fmt: skip
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout)
    assert set(report["tasks"]) == {"stack_cube", "carrot_on_plate"}
    for entry in report["tasks"].values():
        assert entry["trials"] == 1 and 0 <= entry["ci95_low"] <= entry["rate"] <= entry["ci95_high"] <= 1
        assert entry["endpoint_spread_cm_median"] > 0


def test_loading_checkpoints_in_threads_at_once_leaves_stdout_alone(tiny_pretrain):
    """LeRobot's load print is silenced by swapping sys.stdout; loads racing in the flywheel's task threads used to
    restore each other's buffer, and a `--json` flywheel printed nothing at the end."""
    import sys
    from concurrent.futures import ThreadPoolExecutor

    from veritas_core.generators.lerobot_adapter import LeRobotGenerator

    before = sys.stdout
    with ThreadPoolExecutor(4) as pool:
        list(pool.map(lambda _: LeRobotGenerator(tiny_pretrain[2].checkpoint), range(8)))
    assert sys.stdout is before


def test_a_checkpoint_trained_on_other_features_is_refused_at_load_naming_them(tiny_pretrain, tmp_path):
    """Another robot's state, another encoder's scene features, a sensor this suite lacks: refused before the
    weights load (whose error would name no feature), not at the first forward pass."""
    other = shutil.copytree(tiny_pretrain[2].checkpoint, tmp_path / "other")
    config = json.loads((other / "config.json").read_text())
    config["input_features"]["observation.state"]["shape"] = [14]
    config["input_features"]["observation.environment_state"]["shape"] = [99]
    config["input_features"]["observation.wrist_force"] = {"type": "STATE", "shape": [6]}
    (other / "config.json").write_text(json.dumps(config))
    with pytest.raises(CheckpointError) as err:
        LeRobotGenerator(other)
    message = str(err.value)
    assert "observation.state has shape (14,)" in message and "observation.environment_state has shape (99,)" in message
    assert "observation.wrist_force" in message and str(other) in message


def test_ema_saves_the_moving_average_started_at_the_loaded_weights_and_trains_on_its_own(tmp_path):
    """ema_decay: lerobot-train's `policy.update()` after each optimiser step moves the average; the file saved
    holds d^3 w0 + (1-d)(d^2 w1 + d w2 + w3) after three steps, and the live weights stay the trained ones."""
    import torch
    from lerobot.configs.types import FeatureType, PolicyFeature
    from safetensors.torch import load_file

    from veritas_core.generators.flow_policy.configuration_veritas_flow import VeritasFlowConfig
    from veritas_core.generators.flow_policy.modeling_veritas_flow import VeritasFlowPolicy

    decay = 0.5
    config = VeritasFlowConfig(chunk_size=2, n_action_steps=2, hidden_dim=16, num_layers=1, ema_decay=decay)
    config.input_features = {"observation.state": PolicyFeature(FeatureType.STATE, (3,))}
    config.output_features = {"action": PolicyFeature(FeatureType.ACTION, (2,))}
    torch.manual_seed(0)
    policy = VeritasFlowPolicy(config)
    policy.train()
    optimizer = torch.optim.SGD(policy.parameters(), lr=0.1)
    batch = {"observation.state": torch.randn(8, 3), "action": torch.randn(8, 2, 2)}
    snapshots = [{k: v.detach().clone() for k, v in policy.named_parameters()}]
    for _ in range(3):
        loss, _ = policy.forward(batch)
        loss.backward()
        optimizer.step()
        optimizer.zero_grad()
        policy.update()
        snapshots.append({k: v.detach().clone() for k, v in policy.named_parameters()})
    policy.save_pretrained(tmp_path)
    saved = load_file(str(tmp_path / "model.safetensors"))
    w = snapshots
    for name in w[0]:
        expected = decay**3 * w[0][name] + (1 - decay) * (decay**2 * w[1][name] + decay * w[2][name] + w[3][name])
        assert torch.allclose(saved[name], expected, atol=1e-6), name
        assert torch.equal(dict(policy.named_parameters())[name].detach(), w[3][name])  # training goes on from its own
    assert not torch.equal(saved["velocity.0.weight"], w[3]["velocity.0.weight"])
    plain = VeritasFlowPolicy(VeritasFlowConfig(chunk_size=2, n_action_steps=2, hidden_dim=16, num_layers=1,
                                                input_features=config.input_features,
                                                output_features=config.output_features))  # fmt: skip
    plain.train()
    plain.forward(batch)
    plain.update()  # no average without ema_decay: update does nothing, the saved file is the weights
    assert plain._ema is None
    with pytest.raises(ValueError, match="ema_decay must be in"):
        VeritasFlowConfig(ema_decay=1.0)
