"""Content-addressed folders are built once even when several processes ask at the same time, never appear half
built under their final name, and a build killed mid-way leaves nothing the next one trips on."""

from __future__ import annotations

import signal
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import TINY

# Each process asks for the same folder; a build takes long enough that the others arrive while it runs. Every
# build appends to builds.log (outside the folder), so the test can count how many actually built.
ASK = """
import sys, time
from pathlib import Path
from veritas_core.staging import build_once

final, log, die = Path(sys.argv[1]), Path(sys.argv[2]), sys.argv[3] == "die"

def build(target):
    with open(log, "a") as handle:
        handle.write("built\\n")
    target.mkdir()
    (target / "part-1").write_text("half")
    if die:
        import os, signal
        os.kill(os.getpid(), signal.SIGKILL)
    time.sleep(1.0)
    (target / "done").write_text("whole")

built = build_once(final, build, complete=lambda p: (p / "done").is_file())
print("built" if built else "reused")
"""


def _ask(final: Path, log: Path, die: bool = False) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", ASK, str(final), str(log), "die" if die else "live"],
                            stdout=subprocess.PIPE, text=True)  # fmt: skip


def test_three_processes_asking_at_once_build_the_folder_once(tmp_path):
    final, log = tmp_path / "datasets" / "demos-abc", tmp_path / "builds.log"
    asks = [_ask(final, log) for _ in range(3)]
    answers = sorted(p.communicate(timeout=60)[0].strip() for p in asks)
    assert [p.returncode for p in asks] == [0, 0, 0]
    assert answers == ["built", "reused", "reused"]
    assert log.read_text().count("built") == 1
    assert (final / "done").read_text() == "whole"
    assert not list(final.parent.glob("*.staging"))


def test_a_killed_build_leaves_no_final_folder_and_the_next_build_completes(tmp_path):
    final, log = tmp_path / "checkpoints" / "ft-abc", tmp_path / "builds.log"
    killed = _ask(final, log, die=True)
    killed.communicate(timeout=60)
    assert killed.returncode == -signal.SIGKILL
    assert not final.exists() and list(final.parent.glob(".ft-abc.*.staging"))  # the lock died with it
    again = _ask(final, log)
    assert again.communicate(timeout=60)[0].strip() == "built" and again.returncode == 0
    assert (final / "done").is_file() and not list(final.parent.glob("*.staging"))


def test_a_resumable_build_finds_what_its_interrupted_attempt_left_and_removes_it_once_published(tmp_path):
    """A training run's checkpoints outlive an interrupted build (the lerobot-train resume is test_export's)."""
    from veritas_core.staging import build_once, resume_folder

    final = tmp_path / "checkpoints" / "ft-abc"

    def interrupted(target):
        target.mkdir()
        (target.parent / "checkpoint").write_text("step 1000")
        raise KeyboardInterrupt  # what Ctrl-C raises; a SIGKILL runs no cleanup at all

    with pytest.raises(KeyboardInterrupt):
        build_once(final, interrupted, complete=lambda p: (p / "done").is_file(), resumable=True)
    assert not final.exists() and (resume_folder(final) / "checkpoint").read_text() == "step 1000"
    found = []

    def resumed(target):
        found.append((target.parent / "checkpoint").read_text())
        target.mkdir(exist_ok=True)
        (target / "done").write_text("whole")

    assert build_once(final, resumed, complete=lambda p: (p / "done").is_file(), resumable=True)
    assert found == ["step 1000"] and (final / "done").is_file() and not list(final.parent.glob(".*.staging"))


def test_an_incomplete_folder_under_the_final_name_is_an_error_and_kept(tmp_path):
    from veritas_core.staging import StagingError, build_once

    final = tmp_path / "lerobot" / "auto-abc"
    final.mkdir(parents=True)
    (final / "someone's file").write_text("keep me")
    with pytest.raises(StagingError, match="auto-abc exists but is incomplete"):
        build_once(final, lambda target: target.mkdir(), complete=lambda p: (p / "done").is_file())
    assert (final / "someone's file").read_text() == "keep me"


def test_a_build_that_returns_without_a_complete_result_publishes_nothing(tmp_path):
    from veritas_core.staging import StagingError, build_once

    final = tmp_path / "auto-abc"
    with pytest.raises(StagingError, match="without a complete result"):
        build_once(final, lambda target: target.mkdir(), complete=lambda p: (p / "done").is_file())
    assert not final.exists() and not list(tmp_path.glob("*.staging"))


def test_threads_of_one_process_are_excluded_too(tmp_path):
    import threading
    import time

    from veritas_core.staging import exclusive

    inside, most = [0], [0]

    def work():
        with exclusive(tmp_path / "one.lock"):
            inside[0] += 1
            most[0] = max(most[0], inside[0])
            time.sleep(0.005)  # long enough for another thread to try
            inside[0] -= 1

    threads = [threading.Thread(target=work) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert most[0] == 1


PRETRAIN = """
import json, sys
from veritas_core.runtime_env import apply_project_env
apply_project_env()
from veritas_core.config import ExperimentConfig
from veritas_core.generators.pretrain import pretrain

config = ExperimentConfig.model_validate(json.loads(sys.argv[1]))
result = pretrain(config, workers=0, root=sys.argv[2])
print(json.dumps({"checkpoint": str(result.checkpoint), "reused": result.reused}))
"""


@pytest.mark.slow  # two pretrainings from nothing (a minute); the per-name lock is the three-process test's
def test_two_runs_pretraining_on_one_data_root_at_once_build_the_demos_and_checkpoint_once(tmp_path):
    """What a flywheel and `veritas experiment run` started together on one data root do first: before,
    the second died on FileExistsError when the first published the demonstrations."""
    import json

    from conftest import TINY

    config = json.dumps({**TINY, "seed": 7})  # not the session's tiny base: built here from nothing
    runs = [subprocess.Popen([sys.executable, "-c", PRETRAIN, config, str(tmp_path)], stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True) for _ in range(2)]  # fmt: skip
    outputs = [p.communicate(timeout=600) for p in runs]
    assert [p.returncode for p in runs] == [0, 0], [err[-2000:] for _, err in outputs]
    results = [json.loads(out.strip().splitlines()[-1]) for out, _ in outputs]
    assert results[0]["checkpoint"] == results[1]["checkpoint"]
    assert sorted(r["reused"] for r in results) == [False, True]
    assert len(list((tmp_path / "lerobot").glob("demos-*"))) == 1
    assert not list(tmp_path.rglob("*.staging"))


@pytest.mark.parametrize(
    "fault",
    ["oserror", "trainer"],  # ENOSPC raised in this process (an export) / reported by lerobot-train's log tail
)
def test_a_full_disk_mid_build_names_the_folder_and_the_fix_and_keeps_what_was_there(tmp_path, fault):
    import errno

    from veritas_core.generators.lerobot_train import TrainingError
    from veritas_core.staging import DiskFullError, build_once

    done = lambda p: (p / "done").is_file()  # noqa: E731
    before = tmp_path / "lerobot" / "auto-1"
    build_once(before, lambda t: (t.mkdir(), (t / "done").write_text("whole")), complete=done)

    def build(target):
        target.mkdir()
        (target / "part-1").write_text("half")
        if fault == "oserror":
            raise OSError(errno.ENOSPC, "No space left on device", str(target / "part-2"))
        raise TrainingError("lerobot-train exited 1; last lines of train.log:\nOSError: [Errno 28] No space left")

    final = tmp_path / "lerobot" / "auto-2"
    with pytest.raises(DiskFullError, match=r"no space left on the device while building auto-2 .*free space"):
        build_once(final, build, complete=done)
    assert not final.exists() and not list(final.parent.glob(".auto-2.*.staging"))  # nothing half-written
    assert (before / "done").read_text() == "whole"  # what was there before is untouched
    build_once(final, lambda t: (t.mkdir(), (t / "done").write_text("whole")), complete=done)  # space freed: it builds
    assert done(final)


# One writer of the store: one episode run once, committed `commits` times under its own batch ids (a copy with a
# fresh episode id each time), as a flywheel's batches commit.
APPEND = """
import copy, sys, uuid
sys.path.insert(0, sys.argv[4])
from decoys import ExpertAmongDecoys
from veritas_core.data.store import EpisodeStore
from veritas_core.envs.tabletop.env import TabletopEnv
from veritas_core.steering.episode import EpisodeSpec, run_steered_episode
from veritas_core.verifiers import make_verifier

store, tag, commits = EpisodeStore(sys.argv[1]), sys.argv[2], int(sys.argv[3])
env = TabletopEnv("stack_cube", image_size=32)
record = run_steered_episode(env, ExpertAmongDecoys(env), make_verifier("first_sample"), None,
                             EpisodeSpec("stack_cube", 0, None, sample_seed=0), n=2, exec_horizon=8)
for k in range(commits):
    clone = copy.deepcopy(record)
    clone.episode["episode_id"] = uuid.uuid4().hex[:16]
    for row in clone.steps:
        row["episode_id"] = clone.episode["episode_id"]
    store.append([clone], round=0, split="train", batch_id=f"{tag}-{k}", config_hash=tag)
print("done")
"""


def test_two_writers_committing_to_one_store_at_once_lose_no_commit_and_mix_no_batch(tmp_path):
    from veritas_core.data.store import EpisodeStore
    from veritas_core.data.store_check import check_store

    tests = Path(__file__).resolve().parent
    writers = [subprocess.Popen([sys.executable, "-c", APPEND, str(tmp_path / "store"), tag, "6", str(tests)],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
               for tag in ("flywheel-a", "flywheel-b")]  # fmt: skip
    outputs = [w.communicate(timeout=300) for w in writers]
    assert [w.returncode for w in writers] == [0, 0], [err[-2000:] for _, err in outputs]
    rows = EpisodeStore(tmp_path / "store").episodes(frames=False).to_pylist()
    assert sorted(r["batch_id"] for r in rows) == sorted(f"{t}-{k}" for t in ("flywheel-a", "flywheel-b")
                                                         for k in range(6))  # fmt: skip
    assert all(r["batch_id"].startswith(r["config_hash"]) for r in rows)  # each under its own writer's batch
    report = check_store(tmp_path / "store")
    assert report.ok, report.errors()
    assert report.versions["episodes"] == 11  # twelve commits, none lost: versions 0..11


def test_threads_creating_one_fresh_store_at_once_all_commit(tmp_path):
    """Conditions of an experiment run in threads and commit to one store: on a fresh store they used to race to
    write version 0, and all but one failed with "Protocol changed since last commit"."""
    import copy
    import threading
    import uuid

    from decoys import ExpertAmongDecoys

    from veritas_core.data.store import EpisodeStore
    from veritas_core.data.store_check import check_store
    from veritas_core.envs.tabletop.env import TabletopEnv
    from veritas_core.steering.episode import EpisodeSpec, run_steered_episode
    from veritas_core.verifiers import make_verifier

    env = TabletopEnv("stack_cube", image_size=32)
    record = run_steered_episode(env, ExpertAmongDecoys(env), make_verifier("first_sample"), None,
                                 EpisodeSpec("stack_cube", 0, None, sample_seed=0), n=2, exec_horizon=8)  # fmt: skip
    env.close()
    store, start, errors = EpisodeStore(tmp_path / "store"), threading.Barrier(4), []

    def writer(k: int) -> None:
        clone = copy.deepcopy(record)
        clone.episode["episode_id"] = uuid.uuid4().hex[:16]
        for row in clone.steps:
            row["episode_id"] = clone.episode["episode_id"]
        start.wait()
        try:
            store.append([clone], batch_id=f"condition-{k}", round=0, split="eval")
        except Exception as exc:  # the assertion below reports it
            errors.append(repr(exc))

    threads = [threading.Thread(target=writer, args=(k,)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    assert sorted(store.episodes(frames=False).column("batch_id").to_pylist()) == [f"condition-{k}" for k in range(4)]
    assert check_store(tmp_path / "store").ok


MOUNTS = """\
/dev/sda1 / ext4 rw,relatime 0 0
server:/export /shared nfs4 rw,vers=4.2,local_lock=none,addr=10.0.0.2 0 0
server:/old /legacy nfs rw,vers=3,nolock,local_lock=all,addr=10.0.0.2 0 0
bucket /mnt/bucket fuse.s3fs rw,nosuid,nodev 0 0
server:/export/scratch /shared/scratch nfs rw,vers=4.1,local_lock=flock 0 0
"""


def test_a_data_root_whose_locks_hold_on_one_machine_only_is_named():
    from veritas_core.staging import shared_lock_problem

    assert shared_lock_problem(Path("/shared/veritas"), MOUNTS) is None  # NFSv4: flock holds across clients
    assert shared_lock_problem(Path("/home/me/veritas"), MOUNTS) is None  # a local disk
    legacy = shared_lock_problem(Path("/legacy/veritas"), MOUNTS)
    assert "/legacy (NFS mounted local_lock=all, nolock)" in legacy and "this client only" in legacy
    assert "(fuse.s3fs)" in shared_lock_problem(Path("/mnt/bucket/root"), MOUNTS)
    # the longest mount point above the path decides: scratch is its own mount, with client-local flock
    assert "/shared/scratch (NFS mounted local_lock=flock)" in shared_lock_problem(Path("/shared/scratch/r"), MOUNTS)
    assert shared_lock_problem(Path("/shared/scratchy"), MOUNTS) is None  # a sibling, not inside it


def test_a_cluster_run_on_such_a_data_root_is_refused_before_anything_is_written(tmp_path, monkeypatch):
    from flows.flywheel import task_runner
    from veritas_core import staging
    from veritas_core.config import ExperimentConfig

    config = ExperimentConfig.model_validate({**TINY, "runtime": {"task_runner": "dask", "data_root": str(tmp_path),
                                                                  "dask_address": "tcp://10.0.0.5:8786"}})  # fmt: skip
    assert type(task_runner(config)).__name__ == "DaskTaskRunner"  # this machine's /proc/mounts: a local disk
    monkeypatch.setattr(staging, "read_mounts", lambda: f"bucket {tmp_path} fuse.gcsfuse rw 0 0\n")
    with pytest.raises(staging.SharedRootError, match=r"runtime\.dask_address: .*fuse\.gcsfuse.*one machine only"):
        task_runner(config)
    assert list(tmp_path.iterdir()) == []
    local = ExperimentConfig.model_validate({**TINY, "runtime": {"task_runner": "process", "data_root": str(tmp_path)}})
    assert type(task_runner(local)).__name__ == "ThreadPoolTaskRunner"  # one machine: its locks are the ones used
