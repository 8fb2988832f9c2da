"""Steering, the episode store, MCAP logs, success filtering and parallel batches."""

from __future__ import annotations

import copy
import json
import os
import signal

import numpy as np
import pytest
from decoys import ExpertAmongDecoys

from veritas_core.steering.episode import EpisodeSpec, run_steered_episode, select_best


@pytest.fixture(scope="module")
def env():
    from veritas_core.envs.tabletop.env import TabletopEnv

    e = TabletopEnv("carrot_on_plate", image_size=128)
    yield e
    e.close()


def run(env, verifier_name, layout=0, **params):
    from veritas_core.planning.planners import OfflinePlanner
    from veritas_core.verifiers import make_verifier

    spec = EpisodeSpec("carrot_on_plate", layout, None, sample_seed=layout)
    planner = OfflinePlanner() if verifier_name == "veritas" else None
    return run_steered_episode(env, ExpertAmongDecoys(env), make_verifier(verifier_name, **params), planner, spec,
                               n=4, exec_horizon=1)  # fmt: skip


def test_ties_go_to_the_lowest_index_and_nan_never_wins():
    assert select_best(np.array([0.2, 0.5, 0.5])) == 1
    assert select_best(np.array([np.nan, 0.1])) == 1


def test_veritas_steering_beats_first_sample_on_a_constructed_case(env):
    """The expert's action hides among decoys: first-sample always runs a decoy, VERITAS finds the expert.
    Depth-aware: in the paper's pixel-only form the carry above the plate already lands on the last waypoints'
    pixels (the viewing ray hides height), the trace completes early, every candidate then scores 1, and the
    tie goes to row 0, a decoy here (measured: 0/2 on these layouts; 2/2 depth-aware)."""
    first = [run(env, "first_sample", layout) for layout in (0, 5)]
    steered = [run(env, "veritas", layout, depth_aware=True) for layout in (0, 5)]
    assert sum(r.episode["success"] for r in steered) > sum(r.episode["success"] for r in first)
    record = steered[0]
    assert record.plan["stand_in"] and record.episode["decisions"] == len(record.decisions)
    assert len(record.steps) == record.episode["length"]
    assert all(len(s["scores"]) == 4 for s in record.steps)
    for key in ("sample_s", "verify_s", "act_s", "render_s"):
        assert record.episode[key] >= 0
    assert record.episode["render_s"] > 0 and record.episode["act_s"] > 0
    # how it ended, for the failure taxonomy: a success is released, on the target
    assert record.episode["success"] and record.episode["held_at_end"] is False
    assert 0 <= record.episode["final_target_distance_m"] < 0.05


def test_episode_ids_come_from_what_defines_the_episode(env, tmp_path):
    """Two runs of one episode get one id (so two data roots built by one command hold the same episodes); another
    sampling seed or batch gets another. A re-run after an append killed between its two commits does not read
    its steps twice: the orphan rows under its id are deleted first."""
    import pyarrow as pa
    from deltalake import write_deltalake

    from veritas_core.data.store import STEP_SCHEMA, EpisodeStore
    from veritas_core.steering.episode import episode_id_of
    from veritas_core.verifiers import make_verifier

    spec = EpisodeSpec("carrot_on_plate", 0, None, sample_seed=0)
    meta = {"batch_id": "b1", "round": 1}
    first = episode_id_of(spec, meta, "first_sample", 1, 4)
    assert first == episode_id_of(spec, dict(meta), "first_sample", 1, 4)
    assert first != episode_id_of(EpisodeSpec("carrot_on_plate", 0, None, sample_seed=1), meta, "first_sample", 1, 4)
    assert first != episode_id_of(spec, {**meta, "batch_id": "b2"}, "first_sample", 1, 4)
    # which config asked for the batch is not what the episode is: a fine-tuning setting moves the config hash
    assert episode_id_of(spec, {**meta, "config_hash": "a"}, "first_sample", 1, 4) == episode_id_of(
        spec, {**meta, "config_hash": "b"}, "first_sample", 1, 4
    )
    a = run(env, "first_sample", 0)
    again = run_steered_episode(env, ExpertAmongDecoys(env), make_verifier("first_sample"), None, spec, n=4,
                                exec_horizon=1)  # fmt: skip
    assert a.episode["episode_id"] == again.episode["episode_id"]
    store = EpisodeStore(tmp_path / "store")
    store.append([run(env, "first_sample", 3)], round=0, split="train")
    # the killed append: its steps committed, its episode row never
    write_deltalake(str(store.steps_path), pa.Table.from_pylist(a.steps, schema=STEP_SCHEMA), mode="append")
    store.append([again], round=0, split="train")
    assert store.steps([a.episode["episode_id"]]).num_rows == a.episode["length"]


def test_store_round_trip_versions_and_readers(env, tmp_path):
    import duckdb
    import polars as pl

    from datasets import Dataset
    from veritas_core.data.store import EpisodeStore

    store = EpisodeStore(tmp_path / "store")
    a = run(env, "first_sample", 0)
    b = run(env, "first_sample", 3)
    v0 = store.append([a], round=0, split="train", config_hash="cfg", checkpoint_id="ck")
    v1 = store.append([b], round=1, split="eval", config_hash="cfg", checkpoint_id="ck")
    assert v1 == v0 + 1 == store.version()
    assert store.episodes(version=v0).num_rows == 1 and store.episodes().num_rows == 2
    row = store.episodes(version=v0).to_pylist()[0]
    assert row["episode_id"] == a.episode["episode_id"] and row["round"] == 0 and row["split"] == "train"
    steps = store.steps([a.episode["episode_id"]])
    assert steps.num_rows == a.episode["length"]
    assert steps.column("t").to_pylist() == sorted(steps.column("t").to_pylist())
    assert steps.column("frame_png")[0].as_py()[:8] == b"\x89PNG\r\n\x1a\n"
    np.testing.assert_allclose(steps.column("action")[0].as_py(), a.steps[0]["action"])
    # other readers see the same table
    path = str(store.episodes_path)
    files = store.parquet_files("episodes")
    assert duckdb.sql(f"select count(*) from read_parquet({files!r})").fetchall()[0][0] == 2
    assert pl.read_delta(path).height == 2
    assert pl.read_delta(path, version=v0).height == 1
    assert Dataset.from_parquet(store.parquet_files("episodes")).num_rows == 2


def test_a_store_written_before_columns_were_added_still_reads_and_takes_new_episodes(env, tmp_path):
    import pyarrow as pa
    from deltalake import write_deltalake

    from veritas_core.data.store import EPISODE_SCHEMA, STEP_SCHEMA, EpisodeStore

    store = EpisodeStore(tmp_path / "store")
    old = run(env, "first_sample", 0)
    new_steps = {"candidates", "oracle"}
    old_steps = pa.schema([f for f in STEP_SCHEMA if f.name not in new_steps])
    old_episodes = pa.schema([f for f in EPISODE_SCHEMA if f.name != "audit_s"])
    write_deltalake(str(store.steps_path), pa.Table.from_pylist(old.steps, schema=old_steps))  # an older layout
    row = {**old.episode, "steps_version": 0, "plan_json": None, "batch_id": "b0", "split": "train", "round": 0}
    write_deltalake(str(store.episodes_path), pa.Table.from_pylist([row], schema=old_episodes))
    assert store.steps().column("oracle").null_count == old.episode["length"]  # read as nulls
    store.append([run(env, "first_sample", 3)], round=0, split="train")  # the new columns join the table
    rows = store.episodes().to_pylist()
    assert (len(rows) == 2 and rows[0]["audit_s"] is None) or rows[1]["audit_s"] is None
    firsts = [s for s in store.steps().to_pylist() if s["candidates"] is not None]
    assert len(firsts) == rows[-1]["decisions"] or len(firsts) == rows[0]["decisions"]


def test_a_store_whose_first_commit_is_still_being_written_does_not_exist_yet(env, tmp_path):
    from veritas_core.data.store import EpisodeStore, StoreError

    store = EpisodeStore(tmp_path / "store")
    log = store.episodes_path / "_delta_log"
    log.mkdir(parents=True)
    (log / "_commit_3f2a.json.tmp").write_text("{}")  # what delta-rs leaves there before its rename
    assert not store.exists() and store.version() is None
    with pytest.raises(StoreError, match="no episode store"):
        store.episodes()
    (log / "_commit_3f2a.json.tmp").unlink()
    store.append([run(env, "first_sample", 0)], round=0, split="train", config_hash="cfg", checkpoint_id="ck")
    assert store.exists() and store.version() == 0 and store.episodes().num_rows == 1


def test_mcap_file_reads_back_with_schemas_and_counts(env, tmp_path):
    from mcap.reader import make_reader

    from veritas_core.data.mcap_log import write_episode_mcap

    record = run(env, "veritas", 0)
    path = write_episode_mcap(tmp_path / "e.mcap", record, env.camera, {"episode_id": "e1", "config_hash": "abc"})
    with path.open("rb") as stream:
        reader = make_reader(stream)
        summary = reader.get_summary()
        schemas = {s.name for s in summary.schemas.values()}
        counts = {summary.channels[c].topic: n for c, n in summary.statistics.channel_message_counts.items()}
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
        first_annotation = next(json.loads(m.data) for _, c, m in reader.iter_messages(topics=["/candidates"]))
    assert {"foxglove.CompressedImage", "foxglove.ImageAnnotations", "foxglove.FrameTransform"} <= schemas
    steps, decisions = record.episode["length"], record.episode["decisions"]
    assert counts == {"/camera": steps, "/ee": steps, "/trace": 1, "/candidates": decisions, "/decision": decisions}
    assert metadata["veritas"] == {"episode_id": "e1", "config_hash": "abc"}
    thickness = [p["thickness"] for p in first_annotation["points"]]
    assert len(thickness) == 4 and thickness.count(2.0) == 1  # the chosen candidate is drawn distinct
    assert not list(tmp_path.glob(".*.tmp"))


def test_an_episode_rendering_only_what_it_reads_is_the_same_episode_with_fewer_frames(env, tmp_path):
    """evaluate.frames = decisions: the frames the verifier and generator read at each decision and the final one
    are rendered, the rest skipped. Rendering never touches the physics, so the episode is the same step for step,
    its kept frames byte for byte; its MCAP file carries the frames it has."""
    from mcap.reader import make_reader

    from veritas_core.data.mcap_log import write_episode_mcap
    from veritas_core.planning.planners import OfflinePlanner
    from veritas_core.steering.episode import _renders_on_demand
    from veritas_core.verifiers import make_verifier

    spec = EpisodeSpec("carrot_on_plate", 0, None, sample_seed=3)
    runs = {frames: run_steered_episode(env, ExpertAmongDecoys(env), make_verifier("veritas", depth_aware=True),
                                        OfflinePlanner(), spec, n=4, exec_horizon=2, frames=frames)
            for frames in ("every_step", "decisions")}  # fmt: skip
    every, decisions = runs["every_step"], runs["decisions"]
    assert env.render_rgb  # switched back on for the next episode
    strip = ("frame_png",)
    assert [{k: v for k, v in r.items() if k not in strip} for r in every.steps] == \
        [{k: v for k, v in r.items() if k not in strip} for r in decisions.steps]  # fmt: skip
    timing = ("reset_s", "sample_s", "verify_s", "act_s", "render_s")
    assert {k: v for k, v in every.episode.items() if k not in timing} == \
        {k: v for k, v in decisions.episode.items() if k not in timing}  # fmt: skip
    first_of_decision = [i == 0 or s["decision"] != every.steps[i - 1]["decision"] for i, s in enumerate(every.steps)]
    assert all(s["frame_png"] for s in every.steps)
    assert [bool(s["frame_png"]) for s in decisions.steps] == first_of_decision and sum(first_of_decision) > 3
    assert all(
        a["frame_png"] == b["frame_png"]
        for a, b, first in zip(every.steps, decisions.steps, first_of_decision, strict=True)
        if first
    )
    path = write_episode_mcap(tmp_path / "d.mcap", decisions, env.camera, {"episode_id": "d"})
    with path.open("rb") as stream:
        summary = make_reader(stream).get_summary()
    counts = {summary.channels[c].topic: n for c, n in summary.statistics.channel_message_counts.items()}
    assert counts["/camera"] == decisions.episode["decisions"] and counts["/ee"] == decisions.episode["length"]
    # a verifier that tracks objects through every frame gets every frame; an unknown setting is refused
    assert not _renders_on_demand(env, make_verifier("heuristic"), "decisions")
    assert _renders_on_demand(env, make_verifier("veritas"), "decisions")
    with pytest.raises(ValueError, match="frames must be one of"):
        _renders_on_demand(env, make_verifier("veritas"), "sometimes")


def test_evaluation_frames_key_only_the_batches_they_change():
    """evaluate.frames moves the ids of the evaluation and validation batches it changes, and nothing else: a
    collection, an audited batch and every batch under `every_step` keep the ids they had, and no config hash or
    lineage name moves with the setting left at its default."""
    from veritas_core.config import ExperimentConfig, config_hash, config_key_record
    from veritas_core.pipeline.flywheel import frames_of, rollout_key

    def config(**evaluate):
        return ExperimentConfig.model_validate({"name": "q", "evaluate": evaluate})

    decisions, every = config(), config(frames="every_step")
    checkpoint = "checkpoints/pretrain-0fa1960c5b63b705/pretrained_model"
    key = {
        name: {
            purpose: rollout_key(c, checkpoint, "carrot_on_plate", purpose, "base", 1)
            for purpose in ("collect", "validate", "eval")
        }
        for name, c in (("d", decisions), ("e", every))
    }
    assert key["d"]["collect"] == key["e"]["collect"]
    assert key["d"]["eval"] != key["e"]["eval"] and key["d"]["validate"] != key["e"]["validate"]
    audited = "first_sample:n=5,audit=true"
    assert rollout_key(decisions, checkpoint, "carrot_on_plate", "eval", audited, 0) == \
        rollout_key(every, checkpoint, "carrot_on_plate", "eval", audited, 0)  # fmt: skip
    assert frames_of(decisions, "collect", False) == frames_of(decisions, "eval", True) == "every_step"
    assert frames_of(decisions, "eval", False) == "decisions"
    # at its default the setting is not in the record keys read, so hashes recorded before it existed still hold
    assert "frames" not in config_key_record(decisions.model_dump(mode="json"))["evaluate"]
    assert config_hash(every) != config_hash(decisions)


def test_selection_rules_and_ids(env, tmp_path):
    from veritas_core.data.selection import OfflineJudge, select_episodes
    from veritas_core.data.store import EpisodeStore

    store = EpisodeStore(tmp_path / "store")
    good = run(env, "veritas", 0, depth_aware=True)
    bad = run(env, "first_sample", 0)
    store.append([good, bad], round=0, split="train")
    sim = select_episodes(store, rule="sim_success")
    assert set(sim.episode_ids) == {r.episode["episode_id"] for r in (good, bad) if r.episode["success"]}
    assert sim.episode_ids and sim.selection_id == select_episodes(store, rule="sim_success").selection_id
    judged = select_episodes(store, rule="vlm_judge", judge=OfflineJudge())
    assert OfflineJudge.stand_in and set(judged.judged) == {good.episode["episode_id"], bad.episode["episode_id"]}
    assert judged.judged[good.episode["episode_id"]] == good.episode["success"]
    assert select_episodes(store, rule="sim_success", rounds=[1]).episode_ids == ()
    with pytest.raises(ValueError, match="unknown selection rule"):
        select_episodes(store, rule="vibes")
    # Another experiment appends to the store: the same episodes selected again are the same selection.
    other = copy.deepcopy(bad)
    other.episode["episode_id"] = "another-experiment"
    for step in other.steps:
        step["episode_id"] = "another-experiment"
    store.append([other], round=1, split="train")
    later = select_episodes(store, rule="sim_success", rounds=[0])
    assert later.store_version > sim.store_version and later.episode_ids == sim.episode_ids
    assert (
        later.selection_id
        == select_episodes(store, rule="sim_success", rounds=[0], version=sim.store_version).selection_id
    )


def tiny_settings(tiny_pretrain, tmp_path, verifier="veritas"):
    from veritas_core.steering.batch import SteerSettings

    params = {"depth_aware": True} if verifier == "veritas" else {}
    meta = {"config_hash": "cfg", "checkpoint_id": "tiny", "round": 0, "split": "train"}
    return SteerSettings(str(tiny_pretrain[2].checkpoint), n=3, exec_horizon=4, verifier=verifier,
                         verifier_params=params, planner={"kind": "offline"}, mcap_dir=str(tmp_path / "mcap"),
                         meta=meta)  # fmt: skip


def whole_episodes_only(store) -> bool:
    rows = store.episodes().to_pylist()
    steps = store.steps().to_pylist()
    per_episode = {}
    for s in steps:
        per_episode[s["episode_id"]] = per_episode.get(s["episode_id"], 0) + 1
    return all(per_episode.get(r["episode_id"]) == r["length"] for r in rows)


def test_parallel_batch_commits_whole_episodes_with_mcap(tiny_pretrain, tmp_path):
    from veritas_core.data.store import EpisodeStore
    from veritas_core.steering.batch import run_batch
    from veritas_core.steering.specs import collection_episodes

    store = EpisodeStore(tmp_path / "store")
    specs = collection_episodes("stack_cube", 2, 500_000) + collection_episodes("carrot_on_plate", 2, 500_000)
    version, rows = run_batch(tiny_settings(tiny_pretrain, tmp_path), specs, store, workers=2, per_job=1)
    assert version == 3 and len(rows) == 4 == store.episodes().num_rows  # one commit per job
    assert whole_episodes_only(store)
    row = store.episodes().to_pylist()[0]
    assert (
        row["config_hash"] == "cfg" and row["verifier"] == "veritas" and row["n"] == 3 and row["planner"] == "offline"
    )
    assert json.loads(row["verifier_params"]) == {"depth_aware": True} and json.loads(row["plan_json"])["stand_in"]
    assert all(os.path.getsize(r["mcap_path"]) > 0 for r in store.episodes().to_pylist())


def test_a_killed_worker_leaves_no_partial_episode_and_the_next_batch_commits(tiny_pretrain, tmp_path):
    import multiprocessing

    from veritas_core.data.store import EpisodeStore
    from veritas_core.steering.batch import BatchError, run_batch
    from veritas_core.steering.specs import collection_episodes

    store = EpisodeStore(tmp_path / "store")
    settings = tiny_settings(tiny_pretrain, tmp_path, verifier="first_sample")
    # Two jobs, one episode and five: the short one commits while the long one is surely mid-way. (Six jobs of
    # one episode raced: under load all of them could finish while the first commit was being written.)
    specs = collection_episodes("stack_cube", 1, 500_000) + collection_episodes("carrot_on_plate", 5, 500_000)
    killed = []

    def kill_one(what, done, total):  # after the first commit, kill a worker: the pool breaks, the long job is lost
        if not killed:
            victim = multiprocessing.active_children()[0]
            os.kill(victim.pid, signal.SIGKILL)
            killed.append(victim.pid)

    with pytest.raises(BatchError, match="did not finish") as err:
        run_batch(settings, specs, store, workers=2, per_job=5, on_progress=kill_one)
    assert killed and err.value.committed == 1 and "1 of 2 jobs" in str(err.value)
    assert store.episodes().num_rows == err.value.committed and whole_episodes_only(store)
    before = store.version()
    version, _ = run_batch(settings, collection_episodes("stack_cube", 1, 600_000), store, workers=0)
    assert version == before + 1 and whole_episodes_only(store)


def test_batches_share_one_pool_of_workers_which_a_killed_worker_does_not_break_for_the_next(tiny_pretrain,
                                                                                             tmp_path):  # fmt: skip
    """The flows' batches go to one pool kept for the process (a spawned worker's imports cost seconds, a round
    has 24 batches): the second batch runs in the same processes as the first, with the episodes a fresh pool
    gives; a worker killed between batches breaks that pool, and the next batch starts a new one and commits."""
    import multiprocessing

    from veritas_core.data.store import EpisodeStore
    from veritas_core.steering.batch import _SHARED, _lost_a_worker, run_batch
    from veritas_core.steering.specs import collection_episodes

    settings = tiny_settings(tiny_pretrain, tmp_path, verifier="first_sample")
    store = EpisodeStore(tmp_path / "store")
    _SHARED.pop(2, None)
    try:
        run_batch(settings, collection_episodes("stack_cube", 2, 700_000), store, workers=2, per_job=1, shared=True)
        pool = _SHARED[2]
        first = {p.pid for p in multiprocessing.active_children()}
        specs = collection_episodes("carrot_on_plate", 2, 700_000)
        _, rows = run_batch(settings, specs, store, workers=2, per_job=1, shared=True)
        assert _SHARED[2] is pool and {p.pid for p in multiprocessing.active_children()} == first
        _, fresh = run_batch(settings, specs, EpisodeStore(tmp_path / "fresh"), workers=2, per_job=1)
        key = lambda r: r["label"]  # noqa: E731
        assert [(r["success"], r["length"]) for r in sorted(rows, key=key)] == [
            (r["success"], r["length"]) for r in sorted(fresh, key=key)]  # fmt: skip
        victim = next(iter(pool._processes.values()))  # one of the kept workers, idle between batches
        victim.kill()
        victim.join(10)
        # Seen from the dead process itself: the executor's own flag comes from its manager thread, later.
        assert _lost_a_worker(pool)
        before = store.version()
        version, _ = run_batch(settings, collection_episodes("stack_cube", 1, 710_000), store, workers=2,
                               shared=True)  # fmt: skip
        assert version == before + 1 and _SHARED[2] is not pool and whole_episodes_only(store)
    finally:
        for pool in _SHARED.values():
            pool.shutdown()
        _SHARED.clear()


def test_a_worker_failure_reaches_the_caller_with_its_message(tiny_pretrain, tmp_path):
    """A bare type name ("CheckpointError") leaves a user nothing to act on: the message comes through the pool."""
    from dataclasses import replace

    from veritas_core.data.store import EpisodeStore
    from veritas_core.steering.batch import BatchError, run_batch
    from veritas_core.steering.specs import collection_episodes

    missing = tmp_path / "no-such-checkpoint"
    settings = replace(tiny_settings(tiny_pretrain, tmp_path, verifier="first_sample"), checkpoint=str(missing))
    with pytest.raises(BatchError, match="CheckpointError: checkpoint folder not found") as err:
        run_batch(settings, collection_episodes("stack_cube", 2, 500_000), EpisodeStore(tmp_path / "s"), workers=1)
    assert str(missing) in str(err.value) and err.value.committed == 0


def test_rollout_command_runs_a_steered_batch_into_the_store(tiny_pretrain, tmp_path):
    from conftest import TINY
    from typer.testing import CliRunner

    from flows.cli import app

    config = tmp_path / "tiny.yaml"
    config.write_text(
        json.dumps({**TINY, "steer": {"n": 2, "exec_horizon": 4}, "runtime": {"data_root": str(tmp_path)}})
    )
    args = ["rollout", "-c", str(config), "--checkpoint", str(tiny_pretrain[2].checkpoint), "--episodes", "1",
            "--workers", "0", "--json"]  # fmt: skip
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout)
    assert report["store_version"] == 1 and report["verifier"] == "veritas" and report["n"] == 2
    assert set(report["tasks"]) == {"stack_cube", "carrot_on_plate"}
    assert (tmp_path / "store" / "episodes" / "_delta_log").is_dir() and list((tmp_path / "mcap").glob("*.mcap"))


def test_steering_experiment_pairs_runs_and_reports_the_ceiling(tiny_pretrain, tmp_path):
    from conftest import TINY

    from veritas_core.config import ExperimentConfig
    from veritas_core.pipeline.experiments import steering_experiment

    config = ExperimentConfig.model_validate({**TINY, "sim": {"tasks": ["stack_cube"]}, "steer": {"n": 2},
                                              "evaluate": {"episodes_per_task": 2}})  # fmt: skip
    run = dict(base_seeds=2, steer_seeds=1, root=tmp_path, workers=0)
    report = steering_experiment(config, str(tiny_pretrain[2].checkpoint), {"veritas": "steered"}, **run)
    entry = report["tasks"]["stack_cube"]
    assert entry["base"]["trials"] == 4 and entry["veritas"]["trials"] == 2
    assert entry["ceiling_any_of_2"]["trials"] == 2 and entry["veritas_minus_base_paired"]["pairs"] == 2
    assert entry["ceiling_any_of_2"]["rate"] >= entry["base"]["rate"] - 1e-9
    # every run is a batch in the data root's store: asked again, nothing runs and the figures are the same
    version = report["store_version"]
    again = steering_experiment(config, str(tiny_pretrain[2].checkpoint), {"veritas": "steered"}, **run)
    assert again["store_version"] == version and again["tasks"] == report["tasks"]


def test_eval_command_runs_the_evaluation_layouts_as_split_eval(tiny_pretrain, tmp_path):
    from conftest import TINY
    from typer.testing import CliRunner

    from flows.cli import app
    from veritas_core.data.store import EpisodeStore

    config = tmp_path / "tiny.yaml"
    config.write_text(json.dumps({**TINY, "steer": {"n": 2}, "verifier": {"name": "first_sample"},
                                  "runtime": {"data_root": str(tmp_path)}}))  # fmt: skip
    args = ["eval", "-c", str(config), "--checkpoint", str(tiny_pretrain[2].checkpoint), "--episodes", "1",
            "--workers", "0", "--json"]  # fmt: skip
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    rows = EpisodeStore(tmp_path / "store").episodes().to_pylist()
    assert {r["split"] for r in rows} == {"eval"} and {r["layout"] for r in rows} == {0}  # fixed configuration 0
    # --plain: the plain policy, the very batch a flywheel round's unsteered condition runs (its id and its n)
    from veritas_core.config import load_config
    from veritas_core.pipeline.flywheel import rollout_key

    plain = CliRunner().invoke(app, [*args, "--plain"])
    assert plain.exit_code == 0, plain.output
    report = json.loads(plain.stdout)
    experiment = load_config(config).model_copy(update={"evaluate": load_config(config).evaluate.model_copy(
        update={"episodes_per_task": 1})})  # fmt: skip
    ckpt = str(tiny_pretrain[2].checkpoint)
    tasks = TINY["sim"]["tasks"]
    assert report["batches"] == {t: rollout_key(experiment, ckpt, t, "eval", "base", 0, 0) for t in tasks}
    assert report["n"] == 1


def test_generator_device_reaches_the_policy_in_every_rollout_worker(monkeypatch):
    """generator.device is where the checkpoint runs: a GPU config must not silently sample on the CPU."""
    from conftest import TINY

    from veritas_core.config import ExperimentConfig
    from veritas_core.generators import lerobot_adapter
    from veritas_core.steering.batch import SteerSettings, steer_job

    seen = {}

    class Reached(Exception):
        pass

    def fake_generator(checkpoint, *, device="cpu", noise_scale=1.0, layout=None):
        seen["device"], seen["layout"] = device, layout
        raise Reached

    monkeypatch.setattr(lerobot_adapter, "LeRobotGenerator", fake_generator)
    experiment = ExperimentConfig.model_validate({**TINY, "generator": {"device": "cuda:1"}})
    settings = SteerSettings.from_config(experiment, "ckpt", None, {})
    with pytest.raises(Reached):
        steer_job(settings, [EpisodeSpec("stack_cube", 0, None, 0)])
    assert settings.device == "cuda:1" and seen["device"] == "cuda:1"
    assert seen["layout"].identity  # no generator.features: the suite as it records


def test_a_vlm_outage_mid_batch_marks_its_episodes_and_the_batch_finishes(tiny_pretrain, tmp_path):
    """The endpoint answers the first episode, returns HTTP 500 for the next two, then comes back: those two run
    unsteered with plan_error saying why, the others are steered by the VLM's trace, and every episode commits."""
    from dataclasses import replace

    from chat_server import ChatServer, completion
    from test_planning import OBJECTS, trace_json

    from veritas_core.data.store import EpisodeStore
    from veritas_core.steering.batch import run_batch
    from veritas_core.steering.specs import collection_episodes

    def answer(body):
        prompt = body["messages"][0]["content"][0]["text"]
        return completion(json.dumps(OBJECTS if "List the objects" in prompt else trace_json()))

    server = ChatServer().reply(200, answer).reply(200, answer).reply(500, "down").reply(500, "down")
    server.reply(200, answer)  # and from then on
    with server:
        planner = {"kind": "openai", "base_url": server.base_url, "model": "test-model", "max_retries": 0,
                   "cache": False, "timeout_s": 5.0}  # fmt: skip
        settings = replace(tiny_settings(tiny_pretrain, tmp_path), planner=planner, verifier_params={})
        store = EpisodeStore(tmp_path / "store")
        _, rows = run_batch(settings, collection_episodes("carrot_on_plate", 4, 700_000), store, workers=0, per_job=4)
    by_seed = sorted(rows, key=lambda r: r["sample_seed"])
    errors = [r["plan_error"] for r in by_seed]
    assert errors[0] is None and errors[3] is None
    assert all(e and e.startswith("VLM endpoint failed") and "HTTP 500" in e for e in errors[1:3]), errors
    assert store.episodes().num_rows == 4 and whole_episodes_only(store)
    stored = sorted(store.episodes().to_pylist(), key=lambda r: r["sample_seed"])
    assert [r["plan_json"] is not None for r in stored] == [True, False, False, True]
    assert [r["plan_error"] is not None for r in stored] == [False, True, True, False]
