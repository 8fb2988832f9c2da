"""`veritas store check`: a good store passes; each kind of damage is named by file or row; --repair restores the
last intact version without deleting anything."""

from __future__ import annotations

import json
import shutil

import pytest
from typer.testing import CliRunner

from flows.cli import app


@pytest.fixture(scope="module")
def good_store(tmp_path_factory):
    """Three commits of two whole episodes each, with MCAP logs: a store as a flywheel leaves it."""
    from decoys import ExpertAmongDecoys

    from veritas_core.data.mcap_log import write_episode_mcap
    from veritas_core.data.store import EpisodeStore
    from veritas_core.envs.tabletop.env import TabletopEnv
    from veritas_core.steering.episode import EpisodeSpec, run_steered_episode
    from veritas_core.verifiers import make_verifier

    root = tmp_path_factory.mktemp("checked")
    store = EpisodeStore(root / "store")
    env = TabletopEnv("stack_cube", image_size=64)
    for commit in range(3):
        records = []
        for k in range(2):
            spec = EpisodeSpec("stack_cube", commit * 2 + k, None, sample_seed=k)
            record = run_steered_episode(env, ExpertAmongDecoys(env), make_verifier("first_sample"), None, spec, n=2,
                                         exec_horizon=4)  # fmt: skip
            path = root / "mcap" / f"{record.episode['episode_id']}.mcap"
            record.episode["mcap_path"] = str(write_episode_mcap(path, record, env.camera, {}))
            records.append(record)
        store.append(records, round=0, split="train")
    env.close()
    return root


def damaged_copy(good_store, tmp_path):
    root = tmp_path / "copy"
    shutil.copytree(good_store, root)
    return root / "store"


def check(store, *extra):
    result = CliRunner().invoke(app, ["store", "check", "--store", str(store), "--json", *extra])
    return result.exit_code, json.loads(result.stdout)


def newest_data_file(table):
    return max(table.glob("*.parquet"), key=lambda p: p.stat().st_mtime_ns)


def test_a_good_store_passes(good_store):
    code, report = check(good_store / "store")
    assert code == 0 and report["ok"] and report["episodes"] == 6
    assert report["versions"] == {"episodes": 2, "steps": 2} and report["files_checked"] == 6


def test_a_truncated_steps_file_is_named_and_repair_restores_the_last_intact_version(good_store, tmp_path):
    store = damaged_copy(good_store, tmp_path)
    victim = newest_data_file(store / "steps")
    victim.write_bytes(victim.read_bytes()[: victim.stat().st_size // 2])  # a writer killed mid-file
    code, report = check(store)
    assert code == 1 and not report["ok"]
    assert any(f["kind"] == "parquet" and f["where"] == str(victim) for f in report["findings"])
    code, repaired = check(store, "--repair")
    assert code == 0 and repaired["ok"], repaired["findings"]
    # both tables went back to the last commit whose steps are intact; the two episodes of the lost commit are
    # named, and their files stay on disk: nothing is deleted, nothing silently
    steps_done, episodes_done = repaired["repaired"]
    assert steps_done.startswith("steps: restored version 1") and episodes_done.startswith("episodes: restored")
    assert len(episodes_done.split("view: ")[1].split(", ")) == 2 and repaired["episodes"] == 4 and victim.is_file()
    assert any(f["kind"] == "parquet_set_aside" for f in repaired["findings"])  # time travel to v2 still fails


def test_a_deleted_log_entry_is_named(good_store, tmp_path):
    store = damaged_copy(good_store, tmp_path)
    entry = store / "episodes" / "_delta_log" / f"{1:020d}.json"
    entry.unlink()
    code, report = check(store)
    assert code == 1 and any(f["kind"] == "log_gap" and f["where"] == str(entry) for f in report["findings"])


def test_episodes_without_their_steps_are_named(good_store, tmp_path):
    from deltalake import DeltaTable

    store = damaged_copy(good_store, tmp_path)
    DeltaTable(str(store / "steps")).restore(1)  # the last commit's steps gone from the latest view
    code, report = check(store)
    missing = [f for f in report["findings"] if f["kind"] == "steps_missing"]
    assert code == 1 and len(missing) == 2 and all("0 step rows" in f["detail"] for f in missing)


def test_a_truncated_mcap_is_named(good_store, tmp_path):
    from veritas_core.data.store_check import mcap_problem

    mcap = next((good_store / "mcap").glob("*.mcap"))
    copy = tmp_path / mcap.name
    copy.write_bytes(mcap.read_bytes()[: mcap.stat().st_size // 2])
    assert mcap_problem(mcap) is None and mcap_problem(copy) and mcap_problem(tmp_path / "gone.mcap") == "missing"


def test_a_flywheel_fails_fast_on_a_damaged_store_naming_the_file(good_store, tmp_path):
    from veritas_core.data.store_check import DamagedStoreError, require_whole_store

    store = damaged_copy(good_store, tmp_path)
    require_whole_store(store)  # whole: passes
    require_whole_store(tmp_path / "not-yet")  # not created yet: passes
    victim = newest_data_file(store / "episodes")
    victim.write_bytes(b"PAR1")
    with pytest.raises(DamagedStoreError, match=victim.name):
        require_whole_store(store)
