"""The flywheel as Prefect flows: a tiny two-round flywheel, run twice (the second run all Cached), a run killed
during rollouts and resumed (no duplicated or missing episodes), and the Dask task runner on a LocalCluster."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import TINY

ROOT = Path(__file__).resolve().parents[1]


def tiny_flywheel(data_root: Path, **overrides) -> dict:
    """Two tasks, 2 collection and 2 evaluation episodes per task, a few fine-tuning steps. Rule `all` (the
    unfiltered baseline) because a 4-step policy succeeds at nothing; everything else is the real pipeline."""
    config = {
        **TINY,
        "steer": {"n": 2, "exec_horizon": 4},
        "rollout": {"episodes_per_task": 2, "episodes_per_job": 1, "workers": 1},
        "evaluate": {"episodes_per_task": 2},
        "finetune": {"steps": 2, "batch_size": 4, "lr": 1e-3, "mix_pretrain_fraction": 0.3},
        "flywheel": {"rounds": 2, "selection_rule": "all", "report_overlays": 2},
        "runtime": {"task_runner": "thread", "data_root": str(data_root)},
    }
    for section, values in overrides.items():
        config[section] = {**config.get(section, {}), **values}
    from veritas_core.config import ExperimentConfig

    return ExperimentConfig.model_validate(config).model_dump(mode="json")


def task_run_states(flow_run_ids: list, settle_s: float = 30.0) -> list[tuple[str, str]]:
    """(task name, state name) of every task run under the given flow runs (and their subflows), once the server
    has recorded their final states: Prefect reports task states as events that the server records a moment
    later, so a query right after the flow can still read a finished task as Running, or as a run with no state
    recorded yet (CI runs did both)."""
    import asyncio

    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import FlowRunFilter, FlowRunFilterParentFlowRunId

    async def fetch():
        async with get_client() as client:
            children = await client.read_flow_runs(
                flow_run_filter=FlowRunFilter(parent_flow_run_id=FlowRunFilterParentFlowRunId(any_=flow_run_ids))
            )
            ids = [*flow_run_ids, *(c.id for c in children)]
            runs = await client.read_task_runs(flow_run_filter=FlowRunFilter(id={"any_": ids}))
            # a run whose first state event is not recorded yet has state None: read it as not settled
            return [
                (r.name, r.state.name if r.state is not None else "Pending")
                for r in runs
                if not r.name.startswith("flywheel-round")
            ]

    deadline = time.monotonic() + settle_s
    states = asyncio.run(fetch())
    while any(state in ("Running", "Pending", "Scheduled") for _, state in states) and time.monotonic() < deadline:
        time.sleep(0.5)
        states = asyncio.run(fetch())
    return states


def flow_run_names(flow_run_id) -> list[str]:
    """The names of a flow run and of its subflow runs, as the UI's run list shows them."""
    import asyncio

    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import FlowRunFilter, FlowRunFilterParentFlowRunId

    async def fetch():
        async with get_client() as client:
            top = await client.read_flow_run(flow_run_id)
            children = await client.read_flow_runs(
                flow_run_filter=FlowRunFilter(parent_flow_run_id=FlowRunFilterParentFlowRunId(any_=[flow_run_id]))
            )
            return [top.name, *sorted(c.name for c in children)]

    return asyncio.run(fetch())


def artifact_keys() -> set[str]:
    import asyncio

    from prefect.client.orchestration import get_client

    async def fetch():
        async with get_client() as client:
            return {a.key for a in await client.read_artifacts(limit=200) if a.key}

    return asyncio.run(fetch())


def test_a_two_round_flywheel_runs_then_reruns_all_cached(harness, tiny_pretrain):
    """The whole chain twice over, steered by a learned verifier, which the flywheel retrains every round on the
    grown store: the counterfactual student, trained on simulator labels, so its bootstrap (the plain policy's own
    sample among N audited candidates) is audited as it runs, and each steered collection runs unaudited and is
    audited by replay when the next round starts (foresight collects through the same train-verifier task); the
    last round's collection, which nothing has read yet, is not. Then the same call again, every task Cached."""
    import logging

    from flows.flywheel import flywheel
    from veritas_core.data.store import EpisodeStore
    from veritas_core.training.finetune import lineage_chain

    config = tiny_flywheel(
        tiny_pretrain[1], verifier={"name": "counterfactual"}, experiments={"foresight_steps": 20}
    )  # the session data root: the tiny base is there
    records: list[logging.LogRecord] = []
    handler = logging.Handler(logging.INFO)
    handler.emit = records.append  # Prefect's run loggers do not propagate to the root logger
    task_logs = logging.getLogger("prefect.task_runs")
    task_logs.addHandler(handler)
    try:
        first = flywheel(config, return_state=True)
    finally:
        task_logs.removeHandler(handler)
    result = first.result()
    # each task's log says what the step did, not only its state
    said = "\n".join(r.getMessage() for r in records)
    assert "successes [" in said and "episodes kept by all" in said and "D_auto: " in said
    assert "-> checkpoint ft-" in said and "round 2 report " in said
    assert len(result["rounds"]) == 2
    # named after what they run, not Prefect's random pair: the run list reads without opening a run
    assert flow_run_names(first.state_details.flow_run_id) == ["flywheel-tiny", "flywheel-tiny-round-1",
                                                              "flywheel-tiny-round-2"]  # fmt: skip
    summaries = [json.loads((Path(r["report"]).parent / "summary.json").read_text()) for r in result["rounds"]]
    models = [s["learned_verifier"] for s in summaries]
    assert all(m["verifier"] == "counterfactual" and m["model"].startswith("learned/counterfactual-") for m in models)
    # round 1 learns from the plain policy's audited bootstrap episodes; round 2 also from round 1's steered ones
    assert models[0]["episodes"] == 2 * 2 and models[1]["episodes"] == 2 * 2 * 2
    assert models[0]["model"] != models[1]["model"]
    assert all(b["verifier"] == "counterfactual" and b["sim_labels"] for s in summaries for b in s["collect"])
    # a steered collection runs unaudited; round 2 audits round 1's by replay before it learns from it, and
    # reports round 1's collecting verifier there
    assert [{"audit=true" in b["condition"] for b in s["collect"]} for s in summaries] == [{False}, {False}]
    assert summaries[0]["earlier_collection_audit"] is None and summaries[1]["collection_audit"] is None
    assert summaries[1]["earlier_collection_audit"]["round"] == 1
    assert summaries[1]["earlier_collection_audit"]["decisions"] > 0
    assert said.count("audited 2 of 2 episodes by replay") == 2  # one batch per task
    meta = json.loads((Path(config["runtime"]["data_root"]) / models[0]["model"]).with_suffix(".json").read_text())
    assert meta["episodes"] == 2 * 2 and meta["decisions"] > 0
    chain = lineage_chain(Path(result["checkpoint"]))
    assert [c["kind"] for c in chain] == ["finetune", "finetune", "pretrain"]  # round 2 fine-tuned round 1's
    # finetune.device auto: lerobot-train on the GPU where torch sees one, else the CPU
    import torch

    from veritas_core.training.finetune import lineage_of

    device = "cuda" if torch.cuda.is_available() else "cpu"
    assert f"--policy.device={device}" in lineage_of(Path(result["checkpoint"]))["lerobot_train_args"]
    report = Path(result["rounds"][1]["report"])
    text = report.read_text()
    assert "fine-tuned + steered" in text and "![success per task" in text and "(VLM stand-in)" in text
    assert (report.parent / "success.png").stat().st_size > 1000  # the student reads no plan: no trace overlays
    keys = artifact_keys()
    for k in (1, 2):  # per round in the UI: the table, the report, and links to where things are
        assert {f"tiny-round-{k}-success", f"tiny-round-{k}-report", f"tiny-round-{k}-checkpoint-link",
                f"tiny-round-{k}-mcap-link", f"tiny-round-{k}-dataset-link"} <= keys  # fmt: skip
    mixed = json.loads((Path(chain[0]["dataset"]) / "veritas_export.json").read_text())["mix"]
    assert mixed["pretraining_episodes"] >= 1  # finetune.mix_pretrain_fraction reached the training data
    episodes = EpisodeStore(Path(config["runtime"]["data_root"]) / "store").episodes().to_pylist()
    # Batches are content-addressed (another test's identical batch is the same episodes), so count by batch id.
    collected = {b["batch_id"] for s in summaries for b in s["collect"]}
    train = [(e["batch_id"], e["label"], e["sample_seed"]) for e in episodes if e["batch_id"] in collected]
    assert len(collected) == 2 * 2 and len(train) == len(set(train)) == 2 * 2 * 2  # 2 rounds x 2 tasks x 2 episodes
    store = EpisodeStore(Path(config["runtime"]["data_root"]) / "store")
    round1 = {b["batch_id"] for b in summaries[0]["collect"]}
    ids = [e["episode_id"] for e in episodes if e["batch_id"] in round1]
    steps = store.steps(ids, columns=["oracle"]).to_pylist()
    assert steps and all(s["oracle"] is not None and len(s["oracle"]) == 2 for s in steps)  # N labels a decision
    assert store.audited_ids(ids) == set(ids)  # labelled by replay, not while collecting
    last = [e["episode_id"] for e in episodes if e["batch_id"] in collected - round1]
    assert not store.audited_ids(last)
    count = len(episodes)

    start = time.perf_counter()
    second = flywheel(config, return_state=True)
    seconds = time.perf_counter() - start
    assert second.result()["rounds"] == result["rounds"]
    assert result["added"] == [1, 2] and second.result()["added"] == []  # a finished lineage target adds nothing
    states = task_run_states([second.state_details.flow_run_id])
    names = {name.split("-")[0] for name, _ in states}
    # readable in the UI's run list: short names (the full condition is in each run's parameters and log)
    assert max(len(name) for name, _ in states) <= 60, max((name for name, _ in states), key=len)
    assert any(name.startswith("collect-steered~") and "-r2@ft-" in name for name, _ in states)
    # the lineage's recorded base is used: pretraining is not asked again
    assert {"select", "materialise", "finetune", "report"} <= names and len(states) >= 20
    assert {state for _, state in states} == {"Cached"}, [s for s in states if s[1] != "Cached"]
    assert len(EpisodeStore(Path(config["runtime"]["data_root"]) / "store").episodes()) == count  # nothing re-ran
    assert seconds < 60

    # A deleted dataset and a deleted checkpoint (to free disk, or because a check found them damaged): the next
    # ordinary run rebuilds those two, and only them, with no flag; every other step is Cached.
    import shutil

    from veritas_core.data.lerobot_io import is_dataset
    from veritas_core.generators.pretrain import has_weights

    auto, tuned = Path(summaries[0]["dataset"]["auto"]), Path(result["checkpoint"]).parent
    shutil.rmtree(auto)
    shutil.rmtree(tuned)
    third = flywheel(config, return_state=True)
    assert third.result()["rounds"] == result["rounds"] and is_dataset(auto) and has_weights(tuned)
    states = task_run_states([third.state_details.flow_run_id])
    assert sorted(name.split("-")[0] for name, state in states if state != "Cached") == ["finetune", "materialise"]


def test_a_round_fine_tuned_from_the_base_learns_every_rounds_successes(harness, tiny_pretrain):
    """flywheel.finetune_from base, with d_auto cumulative: round 2 collects with round 1's checkpoint and is
    compared with it, but fine-tunes the lineage's base on both rounds' verified successes, so each round's policy is
    one fine-tune away from the base however many rounds ran."""
    from flows.flywheel import flywheel
    from veritas_core.pipeline.lineage import Lineage, lineage_rows
    from veritas_core.training.finetune import lineage_chain

    base_started = {
        "finetune_from": "base",
        "d_auto": "cumulative",
        "evaluate_steered": False,
        "lineage": "tiny-from-base",
    }
    config = tiny_flywheel(tiny_pretrain[1], flywheel=base_started)
    result = flywheel(config)
    summaries = [json.loads((Path(r["report"]).parent / "summary.json").read_text()) for r in result["rounds"]]
    base = summaries[0]["checkpoint_in"]
    assert summaries[1]["checkpoint_in"] == summaries[0]["checkpoint_out"] != base  # round 1's collects round 2
    assert summaries[1]["finetuned_from"] == base and "finetuned_from" not in summaries[0]  # round 1's parent is base
    assert [c["kind"] for c in lineage_chain(Path(result["checkpoint"]))] == ["finetune", "pretrain"]
    assert summaries[1]["dataset"]["episodes"] == 2 * summaries[0]["dataset"]["episodes"] == 2 * 2 * 2
    assert f"fine-tuned from the lineage's base `{base}`" in Path(result["rounds"][1]["report"]).read_text()
    assert "fine-tuned - base" in summaries[1]["differences"]  # still against the checkpoint that collected
    rows = lineage_rows(Lineage(tiny_pretrain[1], "tiny-from-base").load())
    assert [(r["kept"], r["d_auto"]) for r in rows[1:]] == [(4, 4), (4, 8)]  # each round's own, and D_auto's
    # a lineage named apart keeps its rounds' results apart from the config's own (results/flywheel-<name>.json)
    pointers = tiny_pretrain[1] / "experiments" / "flywheel"
    latest = json.loads((pointers / "latest-tiny-from-base.json").read_text())
    assert latest["report"] == result["rounds"][1]["report"]
    own = pointers / f"latest-{config['name']}.json"  # other tests' rounds under the config's own name, if any
    if own.exists():
        assert json.loads(own.read_text())["report"] not in {r["report"] for r in result["rounds"]}


KILL_DURING_ROLLOUTS = """
import json, sys
from veritas_core.runtime_env import apply_project_env
apply_project_env()
from flows.flywheel import flywheel
flywheel(json.loads(sys.argv[1]))
"""


# LeRobot's ACT and diffusion, small and from scratch (no hub weights), on what a policy trained elsewhere reads:
# a camera named its own way, the robot's state and the action; no project environment state.
FOREIGN_CAMERA = "observation.images.top"
FOREIGN_POLICIES = {
    "act": {"type": "act", "chunk_size": "8", "n_action_steps": "8", "dim_model": "64", "n_heads": "2",
            "dim_feedforward": "128", "n_encoder_layers": "1", "n_vae_encoder_layers": "1", "latent_dim": "8",
            "pretrained_backbone_weights": "null"},
    "diffusion": {"type": "diffusion", "n_obs_steps": "1", "horizon": "16", "n_action_steps": "8",
                  "drop_n_last_frames": "8", "down_dims": "[32,64]", "noise_scheduler_type": "DDIM",
                  "num_inference_steps": "4", "pretrained_backbone_weights": "null"},
}  # fmt: skip
# The diffusion one is trained elsewhere in its own layout too (generator.features): 96 x 96 frames, the position
# and jaw of the state only, and the jaw first in its action.
FOREIGN_LAYOUTS = {"diffusion": {"image_size": 96, "state": ["x", "y", "z", "gripper_opening"],
                                 "action": ["gripper", "dx", "dy", "dz", "droll", "dpitch", "dyaw"]}}  # fmt: skip


@pytest.mark.parametrize("kind", sorted(FOREIGN_POLICIES))
def test_a_camera_and_state_policy_trained_elsewhere_runs_a_whole_round(harness, tiny_pretrain, tmp_path, kind):
    """ACT and diffusion, trained by plain lerobot-train on an export that holds only a camera (under a key of
    its own), state and action, with no veritas_encoder.json anywhere, run one whole flywheel round: steered
    collection, D_auto with what they read, a lerobot-train fine-tune, evaluation and the report. The diffusion
    one reads and drives the suite in a layout of its own, mapped by generator.features: its D_auto is in it."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from flows.flywheel import flywheel
    from veritas_core.data.export import export_lerobot
    from veritas_core.data.selection import Selection
    from veritas_core.data.store import EpisodeStore
    from veritas_core.dataset_format import PolicyLayout
    from veritas_core.generators.demos import OBS_ENV_STATE
    from veritas_core.generators.lerobot_train import TrainRun, run_lerobot_train
    from veritas_core.pipeline.flywheel import checkpoint_cameras
    from veritas_core.steering.batch import SteerSettings, run_batch
    from veritas_core.steering.specs import collection_episodes

    source = tmp_path / "elsewhere"
    store = EpisodeStore(source / "store")
    settings = SteerSettings(str(tiny_pretrain[2].checkpoint), 2, 4, "first_sample", {}, {"kind": "offline"},
                             meta={"round": 0, "split": "train"})  # fmt: skip
    run_batch(settings, collection_episodes("stack_cube", 2, 810_000), store, workers=0)
    ids = tuple(sorted(store.episodes().column("episode_id").to_pylist()))
    layout = FOREIGN_LAYOUTS.get(kind)
    export = export_lerobot(store, Selection("elsewhere", store.version(), "all", {}, ids), None, source,
                            images="video", image_keys=(FOREIGN_CAMERA,),
                            layout=PolicyLayout.from_dict(layout) if layout else None)  # fmt: skip
    features = LeRobotDataset(f"local/{export.name}", root=export).meta.features
    assert OBS_ENV_STATE not in features and FOREIGN_CAMERA in features
    assert json.loads((export / "veritas_export.json").read_text())["encoder"] is None  # no encoder to find
    run = TrainRun(export, f"local/{export.name}", source / "train", steps=2, batch_size=2, lr=1e-4, num_workers=0,
                   policy_args=FOREIGN_POLICIES[kind])  # fmt: skip
    model = run_lerobot_train(run, source / "train.log")
    assert checkpoint_cameras(model) == [FOREIGN_CAMERA] and not list(model.parent.parent.rglob("veritas_encoder.json"))

    generator = {"kind": "lerobot", "checkpoint": str(model)} | ({"features": layout} if layout else {})
    config = tiny_flywheel(tmp_path / "data", generator=generator,
                           sim={"tasks": ["stack_cube"]}, rollout={"episodes_per_task": 1},
                           evaluate={"episodes_per_task": 1}, finetune={"mix_pretrain_fraction": 0.0},
                           flywheel={"rounds": 1, "lineage": f"foreign-{kind}"})  # fmt: skip
    result = flywheel(config)
    summary = json.loads((Path(result["rounds"][0]["report"]).parent / "summary.json").read_text())
    trained_on = Path(summary["dataset"]["dataset"])
    features = LeRobotDataset(f"local/{trained_on.name}", root=trained_on).meta.features
    assert FOREIGN_CAMERA in features and OBS_ENV_STATE not in features  # D_auto holds what the policy reads
    if layout:  # in the policy's own layout, as it was trained elsewhere
        assert tuple(features[FOREIGN_CAMERA]["shape"][:2]) == (96, 96)
        assert features["observation.state"]["names"] == layout["state"]
        assert features["action"]["names"] == layout["action"]
        # what it samples reaches the robot in the robot's order: read as if it acted in the suite's order, the
        # same draws come out in its own order
        import dataclasses

        from veritas_core.dataset_format import ACTION_NAMES
        from veritas_core.envs.registry import make_env
        from veritas_core.generators.lerobot_adapter import LeRobotGenerator

        mapped = PolicyLayout.from_dict(layout)
        env = make_env("stack_cube", image_size=128)
        try:
            obs = env.reset(layout=0)
            robot = LeRobotGenerator(model, layout=mapped).sample(obs, env.instruction, 2, seed=3).actions
            raw = LeRobotGenerator(model, layout=dataclasses.replace(mapped, action=ACTION_NAMES)).sample(
                obs, env.instruction, 2, seed=3).actions  # fmt: skip
        finally:
            env.close()
        np.testing.assert_allclose(robot, mapped.suite_action(raw), atol=1e-6)
        assert not np.allclose(robot, raw)
    tuned = Path(result["checkpoint"])
    assert checkpoint_cameras(tuned) == [FOREIGN_CAMERA] and json.loads((tuned / "config.json").read_text())[
        "type"] == kind  # fmt: skip
    assert set(summary["eval"]) >= {"base", "steered", "fine-tuned", "fine-tuned + steered"}
    assert Path(result["rounds"][0]["report"]).is_file()


def test_a_flywheel_round_fine_tunes_a_camera_policy_on_its_own_frames(harness, tiny_pretrain, tiny_camera_diffusion):
    """A policy not built here (LeRobot's diffusion, reading the camera, trained by plain lerobot-train) through
    the same flow: sampled N at once and steered, its D_auto exported with the frames it reads, fine-tuned by
    lerobot-train, and the fine-tuned policy evaluated."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from flows.flywheel import flywheel
    from veritas_core.data.lerobot_io import IMAGE_KEY
    from veritas_core.data.store import EpisodeStore
    from veritas_core.generators.lerobot_adapter import LeRobotGenerator
    from veritas_core.pipeline.flywheel import checkpoint_cameras
    from veritas_core.training.finetune import lineage_chain

    model, _ = tiny_camera_diffusion
    # one task, one episode each, no steered evaluation: the chain, not the statistics (the suite's time budget)
    config = tiny_flywheel(tiny_pretrain[1], generator={"kind": "lerobot", "checkpoint": str(model)},
                           sim={"tasks": ["stack_cube"]}, rollout={"episodes_per_task": 1},
                           evaluate={"episodes_per_task": 1},
                           flywheel={"rounds": 1, "evaluate_steered": False, "lineage": "tiny-camera"},
                           finetune={"mix_pretrain_fraction": 0.0, "validation_episodes_per_task": 2})  # fmt: skip
    result = flywheel(config)
    summary = json.loads((Path(result["rounds"][0]["report"]).parent / "summary.json").read_text())
    trained_on = Path(summary["dataset"]["dataset"])
    assert trained_on.name.endswith("-video") and trained_on == Path(summary["dataset"]["with_images"])
    # the fine-tune was validated against its parent on fresh collection layouts, before the round's evaluation
    validation = summary["validation"]
    assert validation["trials"] == 2 and validation["keep"] == (validation["fine_tuned"] >= validation["parent"])
    assert result["checkpoint"] == (summary["fine_tuned"] if validation["keep"] else summary["checkpoint_in"])
    store = EpisodeStore(Path(summary["store"]))
    episodes = store.episodes().to_pylist()
    val = [e for e in episodes if e["split"] == "val"]
    assert {e["batch_id"] for e in val} == {*validation["batches"]["parent"], *validation["batches"]["fine_tuned"]}
    layouts = {split: {e["seed"] for e in episodes if e["split"] == split} for split in ("train", "val", "eval")}
    assert len(val) == 4 and len(layouts["val"]) == 2 and not layouts["val"] & (layouts["train"] | layouts["eval"])
    assert "Validation on 2 fresh collection layouts" in Path(result["rounds"][0]["report"]).read_text()
    assert IMAGE_KEY in LeRobotDataset(f"local/{trained_on.name}", root=trained_on).meta.camera_keys
    tuned = Path(result["checkpoint"])
    assert checkpoint_cameras(tuned) == [IMAGE_KEY] and LeRobotGenerator(tuned).encoder is not None
    assert [c["kind"] for c in lineage_chain(tuned)] == ["finetune", "external"]  # its parent was not built here
    assert set(summary["eval"]) >= {"base", "fine-tuned"}  # the fine-tuned camera policy, evaluated by the same flow
    assert summary["eval"]["fine-tuned"]["overall"]["trials"] == 1


def test_a_flywheel_killed_during_rollouts_resumes_without_duplicates(harness, tiny_pretrain, tmp_path):
    from prefect.settings import PREFECT_API_URL

    from flows.flywheel import flywheel
    from veritas_core.data.store import EpisodeStore

    checkpoint = str(tiny_pretrain[2].checkpoint)
    # what is resumed is the collection: the rest of the round is the two-round test's, so evaluated lightly here
    config = tiny_flywheel(tmp_path, generator={"kind": "lerobot", "checkpoint": checkpoint},
                           rollout={"episodes_per_task": 4}, evaluate={"episodes_per_task": 1},
                           flywheel={"rounds": 1, "evaluate_steered": False},
                           finetune={"mix_pretrain_fraction": 0.0})  # fmt: skip
    store = EpisodeStore(tmp_path / "store")
    env = {**os.environ, "PREFECT_API_URL": PREFECT_API_URL.value(), "PYTHONPATH": str(ROOT)}
    child = subprocess.Popen([sys.executable, "-c", KILL_DURING_ROLLOUTS, json.dumps(config)], env=env, cwd=ROOT,
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)  # fmt: skip

    def collected_so_far() -> dict[str, int]:
        """The collection's committed episodes: id -> the steps-table version its steps were written at."""
        if not store.exists():
            return {}
        rows = store.episodes(frames=False).to_pylist()
        return {e["episode_id"]: e["steps_version"] for e in rows if e["split"] == "train"}

    deadline = time.monotonic() + 240
    while time.monotonic() < deadline and child.poll() is None:
        if len(collected_so_far()) >= 2:  # some jobs committed, the rest still running
            break
        time.sleep(0.2)
    assert child.poll() is None, "the flywheel finished (or died) before it could be killed"
    os.killpg(child.pid, signal.SIGKILL)
    child.wait()
    before = collected_so_far()
    assert 2 <= len(before) < 8

    result = flywheel(config)
    episodes = store.episodes().to_pylist()
    collected = [e for e in episodes if e["split"] == "train"]
    keys = [(e["batch_id"], e["label"], e["sample_seed"]) for e in collected]
    assert len(keys) == len(set(keys)) == 2 * 4  # every collection episode exactly once
    # the killed run's episodes were kept, not run again: each is there with the steps it was written with, whether
    # its task's batch was cut midway (resumed) or had finished before the kill (cached); which of the two a kill
    # lands on is timing, so both count
    after = collected_so_far()
    assert {i: after.get(i) for i in before} == before
    summary = json.loads((Path(result["rounds"][0]["report"]).parent / "summary.json").read_text())
    assert sum(b["trials"] for b in summary["collect"]) == 8
    report = Path(result["rounds"][0]["report"])  # VERITAS collected (the default): its plans drawn on the frames
    assert "## Trace overlays" in report.read_text() and list((report.parent / "overlays").glob("*.png"))


ALL_TASKS = ["spoon_on_towel", "carrot_on_plate", "stack_cube", "eggplant_in_basket"]


def test_a_four_task_round_fans_out_in_episode_jobs_on_a_dask_cluster_bound_to_localhost(
    harness, data_root, shared_builds, tmp_path, monkeypatch
):
    """One whole round of the four-task suite (collection, D_auto, lerobot-train fine-tune, evaluation, report) on
    a scheduler and two worker processes, every batch split into one-episode Dask jobs; then the same round on the
    local runner: the same episodes (ids, outcomes, lengths), the same D_auto and the same fine-tuned checkpoint."""
    from conftest import _pretrained_into
    from distributed import LocalCluster
    from prefect.settings import PREFECT_API_URL

    from flows.flywheel import flywheel, task_runner
    from veritas_core.config import ExperimentConfig
    from veritas_core.data.store import EpisodeStore

    four = ExperimentConfig.model_validate({**TINY, "name": "tiny-four", "sim": {"tasks": ALL_TASKS}})
    checkpoint = str(_pretrained_into(four, data_root, shared_builds).checkpoint)
    overrides = dict(sim={"tasks": ALL_TASKS}, generator={"kind": "lerobot", "checkpoint": checkpoint},
                     rollout={"episodes_per_task": 2, "episodes_per_job": 1}, finetune={"mix_pretrain_fraction": 0.0},
                     flywheel={"rounds": 1, "evaluate_steered": False})  # fmt: skip
    # Worker processes report their task runs to this test's Prefect server, not a temporary one each.
    monkeypatch.setenv("PREFECT_API_URL", PREFECT_API_URL.value())
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=None) as cluster:  # fmt: skip
        assert cluster.scheduler_address.startswith("tcp://127.0.0.1:")
        config = tiny_flywheel(tmp_path / "dask", **overrides,
                               runtime={"task_runner": "dask", "dask_address": cluster.scheduler_address})  # fmt: skip
        assert type(task_runner(ExperimentConfig.model_validate(config))).__name__ == "DaskTaskRunner"
        on_dask = flywheel(config)["rounds"][0]
        workers = {w["id"] for w in cluster.scheduler_info["workers"].values()}
    assert len(workers) == 2
    episodes = EpisodeStore(tmp_path / "dask" / "store").episodes(frames=False).to_pylist()
    # 4 tasks x 2 episodes, collected once and evaluated unsteered with the base and the fine-tuned policy
    assert len(episodes) == 4 * 2 * 3 and {e["task"] for e in episodes} == set(ALL_TASKS)
    # episode-level jobs: each 2-episode batch ran as 2 Dask tasks, 12 batches as 24 jobs over the 2 workers (more
    # jobs than sim tasks: a cluster of more than four workers is used)
    parts = sorted(p.name for p in (tmp_path / "dask" / "locks").glob("*.part*of2.lock"))
    assert len(parts) == 24, parts

    local = flywheel(tiny_flywheel(tmp_path / "local", **overrides))["rounds"][0]
    on_local = EpisodeStore(tmp_path / "local" / "store").episodes(frames=False).to_pylist()
    assert {(e["episode_id"], e["success"], e["length"]) for e in episodes} == {
        (e["episode_id"], e["success"], e["length"]) for e in on_local
    }
    summaries = [json.loads((Path(r["report"]).parent / "summary.json").read_text()) for r in (on_dask, local)]
    selections = [summary["selection"] for summary in summaries]
    assert selections[0]["episodes"] == 8 and selections[0]["selection_id"] == selections[1]["selection_id"]
    assert Path(summaries[0]["checkpoint_out"]).parent.name == Path(summaries[1]["checkpoint_out"]).parent.name


def test_schedule_validates_the_cron_and_needs_a_server(tmp_path, monkeypatch):
    from typer.testing import CliRunner

    import flows.cli as cli
    import flows.cli.runs as runs
    from flows.flywheel import flywheel_deployment
    from veritas_core.config import ExperimentConfig

    config = tmp_path / "tiny.yaml"
    config.write_text(json.dumps(TINY))
    bad = CliRunner().invoke(cli.app, ["schedule", "-c", str(config), "--cron", "every night"])
    assert bad.exit_code == 2 and "not a valid cron expression" in bad.output
    monkeypatch.setattr(runs, "_prefect_server", lambda: None)
    no_server = CliRunner().invoke(cli.app, ["schedule", "-c", str(config), "--cron", "0 2 * * *"])
    assert no_server.exit_code == 1 and "make ui" in no_server.output
    deployment = flywheel_deployment(ExperimentConfig.model_validate(TINY), "0 2 * * *")
    assert deployment.name == "tiny-flywheel" and deployment.schedules[0].schedule.cron == "0 2 * * *"
    assert deployment.parameters["config"]["name"] == "tiny" and deployment.entrypoint.endswith(":flywheel")


def test_a_command_stopped_by_sigterm_stops_the_prefect_server_it_started(tmp_path):
    """Issue: an orphaned uvicorn still serving 90 minutes after its `make test` was stopped; and a flywheel told
    to stop that went on collecting until its in-flight rollout tasks ended. Here a process that imports the CLI
    starts Prefect's temporary server as a flow run would, a worker process and a thread that will not end soon,
    gets SIGTERM, and ends within its grace period, taking the server and the worker with it."""
    script = (
        "import multiprocessing, sys, threading, time\n"
        "import flows.cli, flows.shutdown\n"
        "from prefect.server.api.server import SubprocessASGIServer\n"
        "flows.shutdown.GRACE_S = 1.0\n"
        "if __name__ == '__main__':\n"
        "    server = SubprocessASGIServer()\n"
        "    server.start(timeout=120)\n"
        "    worker = multiprocessing.get_context('spawn').Process(target=time.sleep, args=(300,))\n"
        "    worker.start()\n"
        "    threading.Thread(target=time.sleep, args=(300,)).start()  # a task in flight: joined at exit\n"
        "    print(server.server_process.pid, worker.pid, flush=True)\n"
        "    time.sleep(300)\n"
    )
    env = {**os.environ, "PREFECT_HOME": str(tmp_path / "prefect")}
    process = subprocess.Popen([sys.executable, "-c", script], cwd=ROOT, env=env, stdout=subprocess.PIPE, text=True)
    try:
        server_pid, worker_pid = map(int, process.stdout.readline().split())
        os.kill(server_pid, 0)  # it is up
        process.send_signal(signal.SIGTERM)
        assert process.wait(timeout=60) == 128 + signal.SIGTERM  # not after the in-flight thread's 300 s
    finally:
        if process.poll() is None:
            process.kill()
    for pid, what in ((server_pid, "the Prefect server"), (worker_pid, "a worker process")):
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            try:
                os.kill(pid, 0)
                with open(f"/proc/{pid}/stat") as stat:  # a zombie awaiting init's reap has ended
                    if stat.read().rsplit(")", 1)[1].split()[0] == "Z":
                        break
            except (ProcessLookupError, FileNotFoundError):
                break
            time.sleep(0.2)
        else:
            os.kill(pid, signal.SIGKILL)
            raise AssertionError(f"{what} ({pid}) outlived the process that started it")


# A flywheel in miniature: a flow waiting on a task that takes minutes, in a process with the CLI's signal handling.
FLOW_IN_FLIGHT = """
import time
import flows.cli, flows.shutdown
from prefect import flow, task
flows.shutdown.GRACE_S = 1.0

@task
def collect():
    print("collecting", flush=True)
    time.sleep(300)

@flow
def round_():
    collect.submit().result()

if __name__ == "__main__":
    round_()
"""


def test_a_flow_with_a_task_in_flight_stopped_by_sigterm_ends_within_its_grace_period(tmp_path):
    """Issue 40: a flywheel sent SIGTERM mid-collection went on collecting for minutes. Inside a flow run Prefect's
    own SIGTERM handler replaces the command's, and hands the signal on only once the flow has unwound, which waits
    for its in-flight tasks; its handler now starts the grace period too."""
    env = {**os.environ, "PREFECT_HOME": str(tmp_path / "prefect")}
    process = subprocess.Popen([sys.executable, "-c", FLOW_IN_FLIGHT], cwd=ROOT, env=env, stdout=subprocess.PIPE,
                               text=True)  # fmt: skip
    try:
        deadline = time.monotonic() + 180
        while process.stdout.readline().strip() != "collecting":
            assert process.poll() is None and time.monotonic() < deadline, "the flow never started its task"
        sent = time.monotonic()
        process.send_signal(signal.SIGTERM)
        assert process.wait(timeout=120) == 128 + signal.SIGTERM  # not after the task's 300 s
        assert time.monotonic() - sent < 60
    finally:
        if process.poll() is None:
            process.kill()


def test_the_ui_served_on_another_port_and_host_tells_its_page_that_address(tmp_path):
    """`veritas ui --port P --host H`: the page's API URL (Prefect's /ui-settings) is H:P, not the default port's."""
    import socket
    import urllib.request

    with socket.socket() as probe:  # a free port
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    env = {**os.environ, "PREFECT_HOME": str(tmp_path / "prefect")}
    veritas = Path(sys.executable).with_name("veritas")
    process = subprocess.Popen([str(veritas), "ui", "--port", str(port), "--host", "127.0.0.1"], cwd=ROOT, env=env,
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)  # fmt: skip
    try:
        deadline, settings = time.monotonic() + 120, None
        while settings is None and time.monotonic() < deadline and process.poll() is None:
            for path in ("/ui-settings", "/v1/ui-settings", "/api/ui-settings"):
                try:
                    with urllib.request.urlopen(f"http://127.0.0.1:{port}{path}", timeout=2) as reply:
                        settings = json.loads(reply.read())
                        break
                except (OSError, ValueError):
                    continue
            time.sleep(0.5)
        assert settings is not None, process.stdout.read() if process.poll() is not None else "server not up"
        assert settings["api_url"] == f"http://127.0.0.1:{port}/api"
    finally:
        process.terminate()
        try:
            process.wait(timeout=30)
        except subprocess.TimeoutExpired:
            process.kill()


def test_the_vlm_profile_runs_a_whole_round_through_a_chat_completions_endpoint(harness, tiny_pretrain, tmp_path,
                                                                                 monkeypatch):  # fmt: skip
    """configs/vlm.yaml's steering (the trace verifier, its plans from an OpenAI-compatible endpoint, the key from
    the environment) on the tiny base: every steered episode's plan came over HTTP, the requests are counted, and
    the key is in no file the round wrote."""
    from flows.flywheel import flywheel
    from veritas_core.config import config_warnings, load_config
    from veritas_core.data.store import EpisodeStore
    from veritas_core.planning.stand_in_endpoint import StandInEndpoint

    secret = "sk-test-0123456789abcdef-never-written"
    monkeypatch.setenv("VERITAS_VLM_API_KEY", secret)
    profile = load_config(ROOT / "configs" / "vlm.yaml")
    assert profile.planner.kind == "openai" and profile.verifier.name == "veritas" and config_warnings(profile) == []
    root, started = Path(tiny_pretrain[1]), time.time()  # the session's data root: its tiny base is there
    with StandInEndpoint() as vlm:
        config = tiny_flywheel(root, sim={"tasks": ["stack_cube"]}, rollout={"episodes_per_task": 2},
                               evaluate={"episodes_per_task": 1}, finetune={"mix_pretrain_fraction": 0.0},
                               flywheel={"rounds": 1, "report_overlays": 1, "lineage": "tiny-vlm"},
                               planner={**profile.planner.model_dump(mode="json"), "base_url": vlm.base_url,
                                        "model": "offline-stand-in", "cache": False},
                               verifier=profile.verifier.model_dump(mode="json"))  # fmt: skip
        result = flywheel(config)
        answered = vlm.answered
    summary = json.loads((Path(result["rounds"][0]["report"]).parent / "summary.json").read_text())
    steered = [b for b in summary["collect"] + summary["eval_batches"] if b["verifier"] == "veritas"]
    episodes = EpisodeStore(root / "store").episodes().to_pylist()
    planned = [e for e in episodes if e["batch_id"] in {b["batch_id"] for b in steered}]
    # 2 collected, 1 evaluation layout steered before and after the fine-tune
    assert len(planned) == 2 + 1 + 1 and all(e["planner"] == "openai" and not e.get("plan_error") for e in planned)
    assert answered >= len(planned)  # at least the trace prompt for every steered episode (no reply cache)
    written = [p for p in root.rglob("*") if p.is_file() and p.stat().st_mtime >= started - 1]
    assert written and not [p for p in written if secret.encode() in p.read_bytes()]


def test_a_policy_not_pretrained_here_with_a_pretraining_mix_is_refused_before_any_episode(harness, tiny_pretrain,
                                                                                          tiny_camera_diffusion,
                                                                                          tmp_path):  # fmt: skip
    """A LeRobot checkpoint trained elsewhere has no pretraining data this project knows: a fine-tune mix asks for
    finetune.mix_dataset before the collection, not after it."""
    import pytest

    from flows.flywheel import flywheel

    model, _ = tiny_camera_diffusion
    config = tiny_flywheel(tmp_path, generator={"kind": "lerobot", "checkpoint": str(model)},
                           sim={"tasks": ["stack_cube"]}, flywheel={"rounds": 1, "lineage": "foreign-mix"},
                           finetune={"mix_pretrain_fraction": 0.5})  # fmt: skip
    with pytest.raises(ValueError, match=r"finetune\.mix_dataset"):
        flywheel(config)
    assert not (tmp_path / "store").exists()
