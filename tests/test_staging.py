"""Content-addressed folders are built once even when several processes ask at the same time, never appear half
built under their final name, and a build killed mid-way leaves nothing the next one trips on."""

from __future__ import annotations

import signal
import subprocess
import sys
from pathlib import Path

import pytest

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
