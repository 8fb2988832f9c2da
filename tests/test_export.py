"""Materialising a selection as a LeRobot v3 dataset: it loads offline, lerobot-train trains on it, and a killed
export leaves nothing half-written under the final name."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest


@pytest.fixture(scope="module")
def tiny_store(tiny_pretrain, tmp_path_factory):
    from veritas_core.data.store import EpisodeStore
    from veritas_core.steering.batch import SteerSettings, run_batch
    from veritas_core.steering.specs import collection_episodes

    root = tmp_path_factory.mktemp("export")
    store = EpisodeStore(root / "store")
    settings = SteerSettings(str(tiny_pretrain[2].checkpoint), 2, 4, "first_sample", {}, {"kind": "offline"},
                             meta={"round": 0, "split": "train"})  # fmt: skip
    specs = collection_episodes("stack_cube", 2, 500_000) + collection_episodes("carrot_on_plate", 1, 500_000)
    run_batch(settings, specs, store, workers=0)
    return root, store


def every_episode(store):
    from veritas_core.data.selection import Selection

    ids = tuple(sorted(store.episodes().column("episode_id").to_pylist()))
    return Selection(f"all-{len(ids)}", store.version(), "all", {}, ids)


def test_export_loads_offline_and_lerobot_train_runs_on_it(tiny_pretrain, tiny_store, tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from veritas_core.data.export import export_lerobot
    from veritas_core.generators.features import FeatureEncoder
    from veritas_core.generators.lerobot_train import STEP_COUNT, TrainRun, run_lerobot_train
    from veritas_core.generators.pretrain import FLOW_PLUGIN

    root, store = tiny_store
    selection = every_episode(store)
    encoder = FeatureEncoder.load(tiny_pretrain[2].checkpoint)
    path = export_lerobot(store, selection, encoder, root)
    dataset = LeRobotDataset(f"local/{path.name}", root=path)
    lengths = sorted(store.episodes().column("length").to_pylist())
    assert dataset.meta.info.codebase_version == "v3.0" and dataset.meta.total_episodes == 3
    assert dataset.meta.total_frames == sum(lengths)
    assert dataset[0]["observation.environment_state"].shape == (encoder.dim,)
    assert json.loads((path / "veritas_export.json").read_text())["selection"]["selection_id"] == "all-3"
    assert export_lerobot(store, selection, encoder, root) == path  # reused, not rebuilt
    run = TrainRun(
        path,
        f"local/{path.name}",
        tmp_path / "train",
        steps=2,
        batch_size=4,
        lr=1e-4,
        num_workers=0,
        policy_args={"type": "veritas_flow", "discover_packages_path": FLOW_PLUGIN, "hidden_dim": "32"},
    )
    seen = []
    model = run_lerobot_train(run, tmp_path / "train.log", on_progress=lambda *update: seen.append(update))
    assert (model / "model.safetensors").is_file()
    # progress: the step counter as the real log prints it, and the end reported once training is done
    counts = STEP_COUNT.findall((tmp_path / "train.log").read_bytes())
    assert counts and counts[-1] == (b"2", b"2") and seen[-1] == ("lerobot-train steps", 2, 2)


KILL_MIDWAY = """
import os, signal, sys
from veritas_core.runtime_env import apply_project_env
apply_project_env()
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from veritas_core.data.export import export_lerobot
from veritas_core.generators.features import FeatureEncoder
from veritas_core.data.selection import Selection
from veritas_core.data.store import EpisodeStore

original = LeRobotDataset.save_episode
def save_then_die(self, *args, **kwargs):
    original(self, *args, **kwargs)
    os.kill(os.getpid(), signal.SIGKILL)  # killed after the first episode: no finalize, no rename
LeRobotDataset.save_episode = save_then_die
root, ckpt = sys.argv[1], sys.argv[2]
store = EpisodeStore(root + "/store")
ids = tuple(sorted(store.episodes().column("episode_id").to_pylist()))
export_lerobot(store, Selection("killed", store.version(), "all", {}, ids), FeatureEncoder.load(ckpt), root)
"""


def test_a_killed_export_leaves_no_dataset_and_the_next_one_completes(tiny_pretrain, tiny_store):
    from veritas_core.data.export import auto_dataset_name, export_lerobot
    from veritas_core.data.selection import Selection
    from veritas_core.generators.features import FeatureEncoder

    root, store = tiny_store
    ckpt = tiny_pretrain[2].checkpoint
    done = subprocess.run([sys.executable, "-c", KILL_MIDWAY, str(root), str(ckpt)], capture_output=True)
    assert done.returncode == -9
    final = root / "lerobot" / auto_dataset_name("killed")
    assert not final.exists() and list(final.parent.glob(f".{final.name}.*.staging"))  # only hidden staging
    ids = tuple(sorted(store.episodes().column("episode_id").to_pylist()))
    path = export_lerobot(store, Selection("killed", store.version(), "all", {}, ids), FeatureEncoder.load(ckpt), root)
    assert (path / "meta" / "info.json").is_file() and not list(final.parent.glob(f".{final.name}.*.staging"))


def test_a_verified_success_is_cloned_up_to_just_after_it_first_held():
    """As the demonstrations end IDLE_TAIL steps after the expert is done, so does a success in D_auto: the rest
    is the policy wandering until the step limit."""
    from veritas_core.data.export import auto_dataset_name, training_length
    from veritas_core.generators.demos import IDLE_TAIL

    assert training_length({"success": True, "first_success_step": 20, "length": 60}) == 20 + IDLE_TAIL
    assert training_length({"success": True, "first_success_step": 59, "length": 60}) == 60
    assert training_length({"success": False, "first_success_step": 20, "length": 60}) == 60  # kept whole
    assert training_length({"success": True, "first_success_step": None, "length": 60}) == 60
    assert auto_dataset_name("abc") != auto_dataset_name("abd") and auto_dataset_name("abc", "video").endswith("-video")


def test_denoised_labels_keep_the_motion_and_drop_the_sampling_noise():
    """Smooth motion plus iid noise: the denoised deltas are closer to the motion than the executed ones, the
    summed displacement stays near the executed one, and every jaw command is open or closed."""
    import numpy as np

    from veritas_core.data.export import GRIPPER, denoised_actions

    rng = np.random.default_rng(0)
    t = np.linspace(0, 1, 60)[:, None]
    motion = np.hstack([0.01 * np.sin(2 * np.pi * t + k) for k in range(6)])  # one slow cycle per episode
    jaw = (t[:, 0] < 0.5).astype(float)  # open, then closed on the object
    executed = np.hstack([motion + rng.normal(0, 0.01, motion.shape), (jaw + rng.normal(0, 0.2, 60))[:, None]])
    labels = denoised_actions(executed)
    assert labels.shape == executed.shape
    assert np.abs(labels[:, :GRIPPER] - motion).std() < 0.6 * np.abs(executed[:, :GRIPPER] - motion).std()
    assert np.allclose(labels[:, :GRIPPER].sum(0), executed[:, :GRIPPER].sum(0), atol=0.02)
    assert set(np.unique(labels[:, GRIPPER])) <= {0.0, 1.0}
    assert np.array_equal(labels[:, GRIPPER], (executed[:, GRIPPER] >= 0.5).astype(float))


def test_denoised_export_is_its_own_dataset(tiny_pretrain, tiny_store):
    import numpy as np
    import pyarrow.parquet as pq

    from veritas_core.data.export import ExportError, export_lerobot
    from veritas_core.generators.features import FeatureEncoder

    root, store = tiny_store
    encoder = FeatureEncoder.load(tiny_pretrain[2].checkpoint)
    executed = export_lerobot(store, every_episode(store), encoder, root)
    denoised = export_lerobot(store, every_episode(store), encoder, root, actions="denoised")
    assert denoised != executed
    assert json.loads((denoised / "veritas_export.json").read_text())["actions"] == "denoised"

    def actions(path):
        files = sorted((path / "data").rglob("*.parquet"))
        return np.concatenate([np.stack(pq.read_table(f, columns=["action"])["action"].to_numpy()) for f in files])

    a, b = actions(executed), actions(denoised)
    assert a.shape == b.shape and not np.allclose(a, b)
    assert set(np.unique(b[:, -1])) <= {0.0, 1.0}
    with pytest.raises(ExportError, match="unknown action labels"):
        export_lerobot(store, every_episode(store), encoder, root, actions="smoothed")


def test_chosen_labels_make_every_decision_an_episode_of_the_chunk_the_verifier_chose(tiny_pretrain, tiny_store):
    """flywheel.action_labels=chosen: the verifier's choice at every decision, whole, on the frames it ran from."""
    from veritas_core.data.export import chosen_chunks, export_lerobot
    from veritas_core.data.lerobot_io import read_episodes
    from veritas_core.generators.features import FeatureEncoder

    root, store = tiny_store
    selection = every_episode(store)
    path = export_lerobot(store, selection, FeatureEncoder.load(tiny_pretrain[2].checkpoint), root, actions="chosen")
    episodes = read_episodes(path)
    rows = store.steps(list(selection.episode_ids)).to_pylist()
    by_episode = {}
    for row in rows:
        by_episode.setdefault(row["episode_id"], []).append(row)
    expected = [chunk for episode_id in selection.episode_ids for _, chunk in chosen_chunks(by_episode[episode_id])]
    assert len(episodes) == len(expected) > len(selection.episode_ids)  # one per decision, not one per episode
    for episode, chunk in zip(episodes, expected, strict=True):
        np.testing.assert_allclose(episode.actions, chunk, atol=1e-6)
    first = by_episode[selection.episode_ids[0]]
    head = np.asarray(first[0]["candidates"])[first[0]["chosen"]].reshape(-1, 7)
    np.testing.assert_allclose(episodes[0].actions[:, :6], head[: len(episodes[0].actions), :6], atol=1e-6)
    np.testing.assert_allclose(episodes[0].states, np.array([r["state"] for r in first[: len(episodes[0].actions)]]),
                               atol=1e-6)  # fmt: skip
    assert all(set(np.unique(e.actions[:, -1])) <= {0.0, 1.0} for e in episodes)
    assert "Each episode is one decision" in (path / "README.md").read_text()


def test_an_empty_selection_is_refused(tiny_pretrain, tiny_store):
    from veritas_core.data.export import ExportError, export_lerobot
    from veritas_core.data.selection import Selection
    from veritas_core.generators.features import FeatureEncoder

    root, store = tiny_store
    with pytest.raises(ExportError, match="holds no episodes"):
        export_lerobot(
            store, Selection("none", 0, "sim_success", {}, ()), FeatureEncoder.load(tiny_pretrain[2].checkpoint), root
        )


def test_export_command_refuses_an_empty_selection_loudly(tiny_pretrain, tiny_store, tmp_path):
    from conftest import TINY
    from typer.testing import CliRunner

    from flows.cli import app

    _, store = tiny_store
    config = tmp_path / "tiny.yaml"
    config.write_text(json.dumps(TINY))
    args = ["export", "lerobot", "-c", str(config), "--store", str(store.root), "--rule", "verifier_complete",
            "--checkpoint", str(tiny_pretrain[2].checkpoint), "--out", str(tmp_path), "--json"]  # fmt: skip
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 1 and "holds no episodes" in result.output


def test_the_export_command_takes_collection_episodes_only_unless_asked_and_writes_a_card(tiny_pretrain, tmp_path):
    """Evaluation layouts are what a policy is judged on: a default export never holds them. Each dataset carries a
    card (features, rate, where its episodes come from, the policy settings its short episodes allow)."""
    from conftest import TINY
    from typer.testing import CliRunner

    from flows.cli import app
    from veritas_core.data.store import EpisodeStore
    from veritas_core.steering.batch import SteerSettings, run_batch
    from veritas_core.steering.specs import collection_episodes

    store = EpisodeStore(tmp_path / "store")
    for split, task, count in (("train", "stack_cube", 2), ("eval", "carrot_on_plate", 1)):
        settings = SteerSettings(str(tiny_pretrain[2].checkpoint), 2, 4, "first_sample", {}, {"kind": "offline"},
                                 meta={"round": 1, "split": split})  # fmt: skip
        run_batch(settings, collection_episodes(task, count, 500_000), store, workers=0)
    config = tmp_path / "tiny.yaml"
    config.write_text(json.dumps(TINY))
    args = ["export", "lerobot", "-c", str(config), "--store", str(store.root), "--rule", "all",
            "--checkpoint", str(tiny_pretrain[2].checkpoint), "--out", str(tmp_path), "--json"]  # fmt: skip
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    default = json.loads(result.stdout)
    assert default["episodes"] == 2 and default["split"] == "train"
    card = Path(default["card"]).read_text()
    assert "| `observation.state` | float32 | (7,) |" in card and "| `action` | float32 | (7,) |" in card
    assert "| train | 1 |" in card and "eval |" not in card.split("## Where")[1].split("Only")[0]
    assert "5 Hz" in card and "--policy.chunk_size=" in card and "--policy.push_to_hub=false" in card
    asked = CliRunner().invoke(app, [*args, "--split", "all"])
    assert asked.exit_code == 0 and json.loads(asked.stdout)["episodes"] == 3
    assert "exports evaluation and test episodes" in asked.output
    assert CliRunner().invoke(app, [*args, "--split", "holdout"]).exit_code == 2


def test_the_lerobot_train_command_in_the_docs_runs_as_written_on_a_video_export(tiny_pretrain, tiny_store, tmp_path):
    """docs/lerobot.md's lerobot-train block, run by bash as it stands there (two steps, a small batch), on a video
    export: the flags a LeRobot user needs are in the docs, and they work."""
    import os
    import re

    from veritas_core.data.export import export_lerobot
    from veritas_core.generators.features import FeatureEncoder

    root, store = tiny_store
    dataset = export_lerobot(store, every_episode(store), FeatureEncoder.load(tiny_pretrain[2].checkpoint), root,
                             images="video")  # fmt: skip
    docs = (Path(__file__).resolve().parents[1] / "docs" / "lerobot.md").read_text()
    block = re.search(r"<!-- lerobot-train: begin.*?```bash\n(.*?)```", docs, re.S).group(1)
    assert block.startswith("lerobot-train ") and "..." not in block
    out = tmp_path / "out"
    env = {**os.environ, "DATASET": str(dataset), "STEPS": "2", "BATCH": "2", "OUT": str(out), "HF_HUB_OFFLINE": "1",
           "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}"}  # fmt: skip
    run = subprocess.run(["bash", "-euc", block], env=env, capture_output=True, text=True, timeout=900)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    assert (out / "checkpoints" / "last" / "pretrained_model" / "model.safetensors").is_file()


def test_finetuning_changes_the_policy_and_records_its_lineage(tiny_pretrain, tiny_store, tmp_path):
    import numpy as np
    from typer.testing import CliRunner

    from flows.cli import app
    from veritas_core.data.export import export_lerobot
    from veritas_core.envs.tabletop.env import TabletopEnv
    from veritas_core.generators.features import FeatureEncoder
    from veritas_core.generators.lerobot_adapter import LeRobotGenerator
    from veritas_core.training.finetune import checkpoint_stats, finetune

    root, store = tiny_store
    base = tiny_pretrain[2].checkpoint
    dataset = export_lerobot(store, every_episode(store), FeatureEncoder.load(base), root)
    tuned = finetune(base, dataset, tmp_path, steps=3, lr=1e-2, batch_size=4, config_hash="cfg")
    env = TabletopEnv("stack_cube")
    obs = env.reset(layout=0)
    before = LeRobotGenerator(base).sample(obs, env.instruction, 4, seed=0).actions
    after = LeRobotGenerator(tuned).sample(obs, env.instruction, 4, seed=0).actions
    env.close()
    assert not np.allclose(before, after)
    # the base checkpoint's normalisation statistics were kept, not replaced by D_auto's
    for feature in ("observation.state", "action"):
        np.testing.assert_allclose(checkpoint_stats(tuned)[feature]["mean"], checkpoint_stats(base)[feature]["mean"])
    result = CliRunner().invoke(app, ["lineage", str(tuned), "--json"])
    assert result.exit_code == 0, result.output
    chain = json.loads(result.stdout)
    assert [c["kind"] for c in chain] == ["finetune", "pretrain"]
    assert chain[0]["selection_id"] == "all-3" and chain[0]["store_version"] == store.version()
    assert chain[0]["config_hash"] == "cfg" and chain[1]["id"] == tiny_pretrain[2].pretrain_id
    assert finetune(base, dataset, tmp_path, steps=3, lr=1e-2, batch_size=4) == tuned  # same inputs: reused


# A fine-tune in a process of its own, killed with its lerobot-train as a session's end kills a flywheel.
FINETUNE = """
import sys
from pathlib import Path
from veritas_core.runtime_env import apply_project_env
apply_project_env()
from veritas_core.training.finetune import finetune

base, dataset, root, steps, every = sys.argv[1:6]
finetune(Path(base), Path(dataset), Path(root), steps=int(steps), lr=1e-3, batch_size=4, checkpoint_every=int(every))
"""


def _weights(checkpoint: Path) -> dict:
    from safetensors.numpy import load_file

    return load_file(checkpoint / "model.safetensors")


def test_a_killed_fine_tune_resumes_from_its_last_checkpoint_to_the_uninterrupted_weights(tiny_pretrain, tiny_store,
                                                                                          tmp_path):  # fmt: skip
    """Issue 40: a killed round resumes with nothing lost. The fine-tune checkpoints every `checkpoint_every`
    steps; killed (the whole process group, SIGKILL) after a checkpoint, the same call goes on from it and ends
    on bitwise the weights of a run that saved only at the end, so the checkpoint's id, which leaves the
    interval out, names one set of weights however often it was killed."""
    import os
    import signal
    import time

    from veritas_core.data.export import export_lerobot
    from veritas_core.generators.features import FeatureEncoder
    from veritas_core.generators.lerobot_train import resumed_from
    from veritas_core.training.finetune import finetune

    root, store = tiny_store
    base = tiny_pretrain[2].checkpoint
    dataset = export_lerobot(store, every_episode(store), FeatureEncoder.load(base), root)
    steps, every = 240, 20  # 200 steps or more start loader workers, as a round's fine-tunes do
    whole = finetune(base, dataset, tmp_path / "whole", steps=steps, lr=1e-3, batch_size=4, checkpoint_every=steps)

    killed_root = tmp_path / "killed"
    process = subprocess.Popen([sys.executable, "-c", FINETUNE, str(base), str(dataset), str(killed_root), str(steps),
                                str(every)], start_new_session=True)  # fmt: skip
    deadline = time.monotonic() + 120
    while not list(killed_root.glob("checkpoints/.ft-*.resume.staging/train/checkpoints/last/training_state")):
        assert process.poll() is None, "the fine-tune ended before its first checkpoint could be interrupted"
        assert time.monotonic() < deadline
        time.sleep(0.05)
    os.killpg(process.pid, signal.SIGKILL)
    assert process.wait(timeout=60) == -signal.SIGKILL
    assert not list(killed_root.glob("checkpoints/ft-*"))  # nothing published under a final name

    seen = []
    resumed = finetune(base, dataset, killed_root, steps=steps, lr=1e-3, batch_size=4, checkpoint_every=every,
                       on_progress=lambda *update: seen.append(update))  # fmt: skip
    assert resumed.parent.name == whole.parent.name  # one id: the interval and the kill are not inputs
    step = resumed_from(resumed.parent / "train.log")
    assert step is not None and 0 < step < steps, step
    assert seen[-1] == ("lerobot-train steps", steps, steps) and all(t == steps and step <= d for _, d, t in seen)
    assert json.loads((resumed / "veritas_lineage.json").read_text())["resumed_from_step"] == step
    tuned, reference = _weights(resumed), _weights(whole)
    assert tuned.keys() == reference.keys()
    assert all(np.array_equal(tuned[name], reference[name]) for name in reference)
    assert not list(killed_root.glob("checkpoints/.*.staging"))  # the kept training folder went with the publish


def test_a_fine_tune_pulled_back_toward_its_parent_is_the_weighted_mean_of_both(tiny_pretrain, tiny_store, tmp_path):
    """finetune.interpolate: weight-space interpolation (WiSE-FT) after the fine-tune, a checkpoint of its own in
    the lineage chain, built once; its weights the weighted mean of parent's and fine-tune's, tensor by tensor."""
    from safetensors.torch import load_file

    from veritas_core.data.export import export_lerobot
    from veritas_core.envs.tabletop.env import TabletopEnv
    from veritas_core.generators.features import FeatureEncoder
    from veritas_core.generators.lerobot_adapter import LeRobotGenerator
    from veritas_core.training.finetune import finetune, interpolate, lineage_chain

    root, store = tiny_store
    base = tiny_pretrain[2].checkpoint
    dataset = export_lerobot(store, every_episode(store), FeatureEncoder.load(base), root)
    tuned = finetune(base, dataset, tmp_path, steps=3, lr=1e-2, batch_size=4)
    mixed = interpolate(base, tuned, 0.25, tmp_path)
    assert mixed.parent.name.startswith("ft-") and mixed != tuned and interpolate(base, tuned, 0.25, tmp_path) == mixed
    assert interpolate(base, tuned, 1.0, tmp_path) == tuned.resolve()
    a, b, m = (load_file(str(p / "model.safetensors")) for p in (base, tuned, mixed))
    moved = [k for k in m if m[k].is_floating_point() and not (a[k] == b[k]).all()]
    assert moved  # the fine-tune moved some weights, and the mix sits a quarter of the way along
    for k in moved:
        assert (m[k] - (0.75 * a[k] + 0.25 * b[k])).abs().max() < 1e-6
    chain = lineage_chain(mixed)
    assert [c["kind"] for c in chain] == ["finetune", "pretrain"]
    assert chain[0]["interpolate"] == 0.25 and chain[0]["steps"] == 3
    env = TabletopEnv("stack_cube")
    try:
        batch = LeRobotGenerator(mixed).sample(env.reset(layout=0), env.instruction, 2, seed=0)
    finally:
        env.close()
    assert batch.actions.shape == (2, 8, 7)
    with pytest.raises(ValueError, match=r"the fine-tune's weight must be in \(0, 1\]"):
        interpolate(base, tuned, 0.0, tmp_path)


def test_fine_tunes_of_one_parent_averaged_are_the_mean_of_their_weights(tiny_pretrain, tiny_store, tmp_path):
    """A model soup of training seeds (training/finetune.py: average): one checkpoint in the lineage chain, built
    once whatever the members' order, its weights the members' mean; members of another parent are refused."""
    from safetensors.torch import load_file
    from typer.testing import CliRunner

    from flows.cli import app
    from veritas_core.data.export import export_lerobot
    from veritas_core.generators.features import FeatureEncoder
    from veritas_core.training.finetune import average, finetune, interpolate, lineage_chain, lineage_of

    root, store = tiny_store
    base = tiny_pretrain[2].checkpoint
    dataset = export_lerobot(store, every_episode(store), FeatureEncoder.load(base), root)
    seeds = [finetune(base, dataset, tmp_path, steps=3, lr=1e-2, batch_size=4, seed=s) for s in (0, 1)]
    soup = average(base, seeds, tmp_path)
    assert soup.parent.name.startswith("ft-") and average(base, seeds[::-1], tmp_path) == soup
    a, b, m = (load_file(str(p / "model.safetensors")) for p in (*seeds, soup))
    moved = [k for k in m if m[k].is_floating_point() and not (a[k] == b[k]).all()]
    assert moved  # the seeds differ, and the soup sits halfway between them
    for k in moved:
        assert (m[k] - (a[k] + b[k]) / 2).abs().max() < 1e-6
    assert [c["kind"] for c in lineage_chain(soup)] == ["finetune", "pretrain"]
    assert len(lineage_of(soup)["inputs"]["average"]) == 2
    with pytest.raises(ValueError, match="not fine-tunes of"):
        average(seeds[0], seeds, tmp_path)
    with pytest.raises(ValueError, match="two fine-tunes or more"):
        average(base, seeds[:1], tmp_path)
    # `veritas blend`: the soup pulled back toward the parent, published where `veritas eval --checkpoint` finds it
    args = ["blend", *map(str, seeds), "--parent", str(base), "--weight", "0.5", "--root", str(tmp_path), "--json"]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    assert Path(json.loads(result.stdout)["checkpoint"]) == interpolate(base, soup, 0.5, tmp_path)
    refused = CliRunner().invoke(app, ["blend", *map(str, seeds), "--parent", str(seeds[0]), "--root", str(tmp_path)])
    assert refused.exit_code == 2 and "not fine-tunes of" in refused.stderr


@pytest.mark.parametrize("mode", ["image", "video"])
def test_export_with_camera_frames_loads_in_lerobot(tiny_pretrain, tiny_store, mode, capfd):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from veritas_core.data.export import export_lerobot
    from veritas_core.data.lerobot_io import IMAGE_KEY
    from veritas_core.generators.features import FeatureEncoder

    root, store = tiny_store
    path = export_lerobot(store, every_episode(store), FeatureEncoder.load(tiny_pretrain[2].checkpoint), root,
                          images=mode)  # fmt: skip
    assert path.name.endswith(f"-{mode}")
    dataset = LeRobotDataset(f"local/{path.name}", root=path)
    assert dataset.meta.features[IMAGE_KEY]["dtype"] == mode and dataset.meta.total_episodes == 3
    frame = dataset[0][IMAGE_KEY]
    assert tuple(frame.shape) == (3, 128, 128) and float(frame.max()) > 0.1  # a real picture, CHW in [0, 1]
    if mode == "video":
        assert list(path.rglob("*.mp4"))
        # libav's progress chatter stays out of the terminal after LeRobot's encoder hands its log back (one
        # line per episode after the first, before runtime_env kept it routed)
        assert "moov atom" not in capfd.readouterr().err


def test_an_export_in_a_policys_own_layout_holds_the_same_episodes_mapped(tiny_pretrain, tiny_store):
    """generator.features for a policy trained elsewhere: the frames resized, the state components it reads in
    its order, its action order. Frame for frame the same episodes as the suite's layout, mapped; its own name."""
    import numpy as np
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from veritas_core.data.export import ExportError, export_lerobot
    from veritas_core.dataset_format import ACTION_NAMES, PolicyLayout
    from veritas_core.generators.features import FeatureEncoder

    root, store = tiny_store
    layout = PolicyLayout(96, ("gripper_opening", "x", "y", "z"), ("gripper", *ACTION_NAMES[:-1]))
    top = ("observation.images.top",)
    plain = export_lerobot(store, every_episode(store), None, root, images="image", image_keys=top)
    mapped = export_lerobot(store, every_episode(store), None, root, images="image", image_keys=top, layout=layout)
    assert mapped.name != plain.name
    a, b = (LeRobotDataset(f"local/{p.name}", root=p) for p in (plain, mapped))
    assert b.meta.features["observation.state"]["shape"] == (4,) and len(a) == len(b)
    assert b.meta.features["action"]["names"] == list(layout.action)
    for i in (0, len(a) - 1):
        np.testing.assert_allclose(b[i]["observation.state"].numpy(), a[i]["observation.state"].numpy()[[6, 0, 1, 2]])
        np.testing.assert_allclose(b[i]["action"].numpy(), a[i]["action"].numpy()[[6, 0, 1, 2, 3, 4, 5]])
        np.testing.assert_allclose(layout.suite_action(b[i]["action"].numpy()), a[i]["action"].numpy())
        assert tuple(b[i]["observation.images.top"].shape) == (3, 96, 96)
        # the resized frame is the same picture: its mean colour within a grey level of the full frame's
        assert abs(float(b[i]["observation.images.top"].mean() - a[i]["observation.images.top"].mean())) < 1 / 255
    assert "gripper_opening, x, y, z" in (mapped / "README.md").read_text()
    with pytest.raises(ValueError, match=r"the action must name each of"):
        PolicyLayout(action=("dx",))
    encoder = FeatureEncoder.load(tiny_pretrain[2].checkpoint)  # the project's environment state keeps its layout
    with pytest.raises(ExportError, match=r"a policy layout .* is for a camera-and-state policy"):
        export_lerobot(store, every_episode(store), encoder, root, layout=layout)


def test_mixing_pretraining_episodes_reaches_the_asked_frame_share(tiny_pretrain, tiny_store):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from veritas_core.data.export import ExportError, export_lerobot, mix_with_pretraining
    from veritas_core.data.lerobot_io import read_episodes
    from veritas_core.generators.features import FeatureEncoder

    root, store = tiny_store
    auto = export_lerobot(store, every_episode(store), FeatureEncoder.load(tiny_pretrain[2].checkpoint), root)
    demos = tiny_pretrain[2].dataset
    mixed = mix_with_pretraining(auto, demos, 0.3, root, seed=0)
    lineage = json.loads((mixed / "veritas_export.json").read_text())["mix"]
    auto_frames = sum(len(e.actions) for e in read_episodes(auto))
    assert lineage["auto_episodes"] == 3 and 1 <= lineage["pretraining_episodes"] < 4  # 4 tiny demos to draw from
    share = lineage["pretraining_frames"] / (lineage["pretraining_frames"] + auto_frames)
    assert share >= 0.3 and not lineage["exhausted"]  # whole episodes: at least the asked share
    dataset = LeRobotDataset(f"local/{mixed.name}", root=mixed)
    assert dataset.meta.total_frames == auto_frames + lineage["pretraining_frames"]
    export = json.loads((mixed / "veritas_export.json").read_text())
    assert export["selection"]["selection_id"] == "all-3"  # the lineage still leads back to the rollouts
    assert mix_with_pretraining(auto, demos, 0.3, root, seed=0) == mixed
    assert json.loads((mix_with_pretraining(auto, demos, 0.9, root) / "veritas_export.json").read_text())["mix"][
        "exhausted"
    ]  # asked for more than there is: all of it, and the lineage says so
    with pytest.raises(ExportError, match="mix_pretrain_fraction"):
        mix_with_pretraining(auto, demos, 1.0, root)


def test_a_mix_for_a_camera_policy_carries_every_frame(tiny_pretrain, tiny_store, tmp_path):
    """D_auto with its frames as video, mixed with pretraining demonstrations that keep theirs as PNG: the mix has
    a frame for every step, D_auto's own and the drawn demonstrations' (pixel for pixel from the PNGs), in D_auto's
    mode; a pretraining set without frames is refused, naming the knob."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from veritas_core.data.export import ExportError, export_lerobot, mix_with_pretraining
    from veritas_core.data.lerobot_io import IMAGE_KEY, image_mode, read_episodes, read_frames, write_dataset
    from veritas_core.generators.features import FeatureEncoder

    root, store = tiny_store
    encoder = FeatureEncoder.load(tiny_pretrain[2].checkpoint)
    auto = export_lerobot(store, every_episode(store), encoder, root, images="video")
    with pytest.raises(ExportError, match="mix_pretrain_fraction=0"):
        mix_with_pretraining(auto, tiny_pretrain[2].dataset, 0.3, root)  # the tiny demos keep no frames
    demos = read_episodes(tiny_pretrain[2].dataset)

    def bar(column: int) -> np.ndarray:  # a white column survives the video codec where it was drawn
        picture = np.zeros((128, 128, 3), dtype=np.uint8)
        picture[:, 2 * column : 2 * column + 2] = 255
        return picture

    bars = [[(7 * i + t) % 60 for t in range(len(demo.actions))] for i, demo in enumerate(demos)]
    with_frames = write_dataset(tmp_path / "demos-png", demos, "local/demos-png", encoder.dim,
                                frames=[[bar(c) for c in b] for b in bars], mode="image")  # fmt: skip
    mixed = mix_with_pretraining(auto, with_frames, 0.3, tmp_path, seed=0)
    lineage = json.loads((mixed / "veritas_export.json").read_text())["mix"]
    assert image_mode(mixed) == "video" and lineage["pretraining_episodes"] >= 1
    dataset = LeRobotDataset(f"local/{mixed.name}", root=mixed, video_backend="pyav")
    assert IMAGE_KEY in dataset.meta.camera_keys
    frames = read_frames(mixed)
    assert [len(f) for f in frames] == [len(e.actions) for e in read_episodes(mixed)]
    assert sum(map(len, frames)) == dataset.meta.total_frames
    drawn = frames[lineage["auto_episodes"] :]
    assert len(drawn) == lineage["pretraining_episodes"]
    for episode in drawn:  # each drawn demonstration brought its own frames, in order
        assert [int(f[64].max(-1).argmax()) // 2 for f in episode] in bars


@pytest.mark.parametrize("mode", ["video", "image"])
def test_lerobots_act_and_diffusion_accept_an_export_with_frames_and_train_a_step_on_it(tiny_pretrain, tiny_store,
                                                                                        mode):  # fmt: skip
    """LeRobot's own checks and a real loss on the export, for two policies this project did not write: the
    camera feature is there with image statistics, fps is the control rate, every episode is longer than the
    chunk, and ACT and diffusion each build from the dataset's metadata and take a gradient step on its batches."""
    import torch
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
    from lerobot.policies.factory import make_policy, make_policy_config, make_pre_post_processors

    from veritas_core.data.export import export_lerobot
    from veritas_core.data.lerobot_io import IMAGE_KEY
    from veritas_core.generators.demos import FPS
    from veritas_core.generators.features import FeatureEncoder

    root, store = tiny_store
    path = export_lerobot(store, every_episode(store), FeatureEncoder.load(tiny_pretrain[2].checkpoint), root,
                          images=mode)  # fmt: skip
    meta = LeRobotDatasetMetadata(f"local/{path.name}", root=path)
    assert meta.fps == FPS and meta.camera_keys == [IMAGE_KEY]
    image_stats = meta.stats[IMAGE_KEY]
    assert np.asarray(image_stats["mean"]).shape == (3, 1, 1) and 0 < np.asarray(image_stats["std"]).min() < 1
    lengths = [int(n) for n in meta.episodes["length"]]
    assert min(lengths) > 8 and sum(lengths) == meta.total_frames
    policies = {
        "act": make_policy_config("act", chunk_size=8, n_action_steps=8, dim_model=64, n_heads=2, dim_feedforward=128,
                                  n_encoder_layers=1, use_vae=False, pretrained_backbone_weights=None, device="cpu"),
        "diffusion": make_policy_config("diffusion", n_obs_steps=1, horizon=16, n_action_steps=8, drop_n_last_frames=8,
                                        down_dims=(32, 64), pretrained_backbone_weights=None, use_group_norm=True,
                                        resize_shape=(64, 64), num_inference_steps=2, device="cpu"),
    }  # fmt: skip
    for name, config in policies.items():
        policy = make_policy(config, ds_meta=meta)  # LeRobot's validate_features runs here
        assert IMAGE_KEY in policy.config.image_features, name
        dataset = LeRobotDataset(f"local/{path.name}", root=path, video_backend="pyav",
                                 delta_timestamps=resolve_delta_timestamps(config, meta))  # fmt: skip
        preprocessor, _ = make_pre_post_processors(config, dataset_stats=meta.stats)
        batch = next(iter(torch.utils.data.DataLoader(dataset, batch_size=2, shuffle=False)))
        loss, _ = policy.forward(preprocessor(batch))
        loss.backward()
        assert torch.isfinite(loss), name


def test_finetune_refuses_bad_inputs_before_any_work_naming_the_file(tiny_pretrain, tiny_store, tmp_path):
    """A truncated checkpoint, a corrupted info.json, a dataset without a feature the policy reads or with
    another encoder's shapes: each a clear error naming the file or feature, and no lerobot-train started."""
    import shutil

    from veritas_core.data.export import export_lerobot
    from veritas_core.generators.features import FeatureEncoder
    from veritas_core.training.finetune import FinetuneInputError, finetune

    root, store = tiny_store
    good_ckpt = tiny_pretrain[2].checkpoint
    good = export_lerobot(store, every_episode(store), FeatureEncoder.load(good_ckpt), root)

    def attempt(ckpt, dataset):
        with pytest.raises(FinetuneInputError) as err:
            finetune(ckpt, dataset, tmp_path / "root", steps=2, lr=1e-4, batch_size=4)
        assert not (tmp_path / "root" / "checkpoints").exists() or not any(
            (tmp_path / "root" / "checkpoints").glob("ft-*")
        )
        return str(err.value)

    truncated = shutil.copytree(good_ckpt, tmp_path / "truncated")
    weights = truncated / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[: weights.stat().st_size // 2])
    assert "model.safetensors" in attempt(truncated, good)

    def dataset_with(name, edit):
        copy = shutil.copytree(good, tmp_path / name)
        info = copy / "meta" / "info.json"
        info.write_text(edit(info.read_text()))
        return copy

    message = attempt(good_ckpt, dataset_with("corrupt", lambda text: text[: len(text) // 2]))
    assert "info.json is not valid JSON" in message and "export the dataset again" in message

    def drop_action(text):
        info = json.loads(text)
        del info["features"]["action"]
        return json.dumps(info)

    assert "has no feature 'action'" in attempt(good_ckpt, dataset_with("no-action", drop_action))

    def other_encoder(text):
        info = json.loads(text)
        info["features"]["observation.environment_state"]["shape"] = [3]
        return json.dumps(info)

    message = attempt(good_ckpt, dataset_with("other-encoder", other_encoder))
    assert "observation.environment_state has shape [3]" in message


def test_a_camera_policy_that_plain_lerobot_train_made_from_an_export_is_steered_here(tiny_pretrain,
                                                                                      tiny_camera_diffusion,
                                                                                      tmp_path):  # fmt: skip
    """The round trip as a user runs it: export with video, LeRobot's own diffusion policy (camera + state +
    environment state) trained by lerobot-train on it (conftest), then loaded, sampled N at once and steered for
    an episode. Its environment-state input is rebuilt from the encoder spec the export carries, found through the
    dataset root lerobot-train recorded; a checkpoint whose dataset is gone fails at load, naming where it
    looked."""
    import shutil

    from veritas_core.data.lerobot_io import IMAGE_KEY
    from veritas_core.data.store import EpisodeStore
    from veritas_core.generators.features import ENCODER_FILE, FeatureEncoder
    from veritas_core.generators.lerobot_adapter import CheckpointError, LeRobotGenerator, find_encoder
    from veritas_core.steering.batch import SteerSettings, run_batch
    from veritas_core.steering.specs import collection_episodes

    model, export = tiny_camera_diffusion
    encoder = FeatureEncoder.load(tiny_pretrain[2].checkpoint)
    assert not (model / ENCODER_FILE).exists()  # plain lerobot-train: nothing of ours beside the weights
    found, looked = find_encoder(model)
    assert found.to_dict() == encoder.to_dict() and looked[-1] == str(export / "veritas_export.json")
    generator = LeRobotGenerator(model)
    assert IMAGE_KEY in generator.config.image_features and generator.encoder.to_dict() == encoder.to_dict()
    runs = EpisodeStore(tmp_path / "store")
    settings = SteerSettings(str(model), n=4, exec_horizon=4, verifier="veritas", verifier_params={},
                             planner={"kind": "offline"}, meta={"round": 0, "split": "eval"})  # fmt: skip
    run_batch(settings, collection_episodes("stack_cube", 1, 700_000), runs, workers=0)
    episode = runs.episodes().to_pylist()[0]
    assert episode["length"] > 0 and runs.steps().num_rows == episode["length"]

    moved = tmp_path / "moved" / "pretrained_model"
    shutil.copytree(model, moved)
    train_config = json.loads((moved / "train_config.json").read_text())
    gone = tmp_path / "deleted-dataset"  # the dataset it was trained on is gone: nothing says how to compute its inputs
    train_config["dataset"]["root"] = str(gone)
    (moved / "train_config.json").write_text(json.dumps(train_config))
    with pytest.raises(CheckpointError, match=r"no veritas_encoder\.json") as err:
        LeRobotGenerator(moved)
    assert str(gone / "veritas_export.json") in str(err.value)


def test_bench_export_measures_what_frames_cost_beside_a_frameless_dataset(tiny_pretrain, tiny_store):
    from typer.testing import CliRunner

    from flows.cli import app

    _, store = tiny_store
    args = ["bench", "export", "--store", str(store.root), "--checkpoint", str(tiny_pretrain[2].checkpoint),
            "--episodes", "2", "--reads", "5", "--json"]  # fmt: skip
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout)
    assert set(report["modes"]) == {"none", "image", "video"} and report["modes"]["none"]["episodes"] == 2
    assert len({m["frames"] for m in report["modes"].values()}) == 1  # the same frames, three ways
    assert report["ratios_over_none"]["image"]["disk"] > 1 and report["ratios_over_none"]["video"]["disk"] > 1


def test_a_fine_tune_with_ema_is_its_own_checkpoint_and_says_so_to_lerobot_train(tiny_pretrain, tiny_store, tmp_path):
    """finetune.ema_decay reaches lerobot-train as --policy.ema_decay, keys the fine-tune only when set (the
    fine-tunes made without it keep their ids), and is refused, naming the setting, on a policy without it."""
    import json

    from veritas_core.data.export import export_lerobot
    from veritas_core.generators.features import FeatureEncoder
    from veritas_core.training.finetune import FinetuneInputError, finetune, lineage_of

    root, store = tiny_store
    base = tiny_pretrain[2].checkpoint
    dataset = export_lerobot(store, every_episode(store), FeatureEncoder.load(base), root)
    plain = finetune(base, dataset, tmp_path, steps=3, lr=1e-2, batch_size=4)
    averaged = finetune(base, dataset, tmp_path, steps=3, lr=1e-2, batch_size=4, ema_decay=0.9)
    assert averaged != plain and "ema_decay" not in lineage_of(plain)["inputs"]
    record = lineage_of(averaged)
    assert record["inputs"]["ema_decay"] == 0.9 and "--policy.ema_decay=0.9" in record["lerobot_train_args"]
    assert json.loads((averaged / "config.json").read_text())["ema_decay"] == 0.9
    # a fine-tune of the averaged checkpoint without EMA says 0, so the parent's saved setting is not inherited
    child = finetune(averaged, dataset, tmp_path, steps=3, lr=1e-2, batch_size=4)
    assert "--policy.ema_decay=0.0" in lineage_of(child)["lerobot_train_args"]
    assert json.loads((child / "config.json").read_text())["ema_decay"] == 0.0
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    for item in base.iterdir():
        if item.is_file():
            (foreign / item.name).write_bytes(item.read_bytes())
    config = json.loads((foreign / "config.json").read_text())
    (foreign / "config.json").write_text(json.dumps({**config, "type": "diffusion"}))
    with pytest.raises(FinetuneInputError, match=r"finetune\.ema_decay is for the embedded veritas_flow"):
        finetune(foreign, dataset, tmp_path, steps=3, lr=1e-2, batch_size=4, ema_decay=0.9)


def test_a_fine_tune_takes_steps_in_proportion_to_its_verified_successes_when_asked(tmp_path):
    """finetune.steps_per_episode: max(steps, ceil(rate x the successes D_auto was exported from)); a pretraining
    mix adds no episode to the count (to a selection's nor to trajectories mixed from elsewhere), and a dataset
    exported elsewhere counts its own episodes. Unset, `steps`,
    and the config keys as they did before the setting existed."""
    from veritas_core.config import ExperimentConfig, config_hash
    from veritas_core.pipeline.flywheel import finetune_steps

    mixed, foreign = tmp_path / "mix", tmp_path / "foreign"
    for folder, episodes in ((mixed, 545), (foreign, 30)):
        (folder / "meta").mkdir(parents=True)
        (folder / "meta" / "info.json").write_text(json.dumps({"total_episodes": episodes}))
    (mixed / "veritas_export.json").write_text(json.dumps({"selection": {"episode_ids": [f"e{i}" for i in range(305)]},
                                                           "mix": {"pretraining_episodes": 240}}))  # fmt: skip
    plain = ExperimentConfig.model_validate({"name": "t", "finetune": {"steps": 2000}})
    scaled = ExperimentConfig.model_validate({"name": "t", "finetune": {"steps": 2000, "steps_per_episode": 20}})
    assert finetune_steps(plain, mixed) == 2000
    assert finetune_steps(scaled, mixed) == 6100 and finetune_steps(scaled, foreign) == 2000  # the floor
    assert finetune_steps(scaled.model_copy(update={"finetune": scaled.finetune.model_copy(
        update={"steps_per_episode": 100.5})}), foreign) == 3015  # fmt: skip
    explicit = ExperimentConfig.model_validate({"name": "t", "finetune": {"steps": 2000, "steps_per_episode": 0}})
    assert config_hash(explicit) == config_hash(plain) != config_hash(scaled)
    # expert demonstrations mixed with the pretraining data (data-scaling's expert K): the 400 of them, not the 640
    expert = tmp_path / "expert-mix"
    (expert / "meta").mkdir(parents=True)
    (expert / "meta" / "info.json").write_text(json.dumps({"total_episodes": 640}))
    mix = {"mix": {"auto_episodes": 400, "pretraining_episodes": 240}}
    (expert / "veritas_export.json").write_text(json.dumps(mix))
    assert finetune_steps(scaled, expert) == 8000
