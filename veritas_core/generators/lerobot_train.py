"""Run the real `lerobot-train` CLI on a local dataset, offline, on the CPU, and collect its checkpoint."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

# lerobot-train's tqdm bar, as it lands in the log: "Training:  42%|####  | 3780/9000 [04:31<06:15, 13.9step/s]"
STEP_COUNT = re.compile(rb"(\d+)/(\d+) \[")
POLL_S = 2.0


# Runs shorter than this start no loader process (TrainRun.num_workers): starting them costs about 16 s here (a
# 2-step fine-tune took 36 s with one, 19 s without).
LOADER_MIN_STEPS = 200


class TrainingError(RuntimeError):
    """lerobot-train failed; the message carries the end of its log."""


@dataclass(frozen=True)
class TrainRun:
    dataset_root: Path
    repo_id: str
    output_dir: Path  # must not exist: lerobot-train refuses to overwrite without --resume
    steps: int
    batch_size: int
    lr: float
    seed: int = 0
    policy_args: dict[str, str] = field(default_factory=dict)  # --policy.<key>=<value>
    init_from: Path | None = None  # a pretrained_model folder to fine-tune from (--policy.path)
    # Loader processes overlap LeRobot's per-sample reads (2-4 ms each for a frameless sample here, about 9 ms
    # with a PNG frame) with the optimiser step. None: two for runs of LOADER_MIN_STEPS or more, none below, where
    # starting them (about 16 s here: they import torch and LeRobot) outlasts the run. Two against one: 600 steps
    # of the quickstart's fine-tune in 80.0 and 82.2 s against 86.2 and 88.1 s, side by side on a busy box, with
    # bitwise the same weights (the sampler draws in the training process; no loader-side randomness).
    num_workers: int | None = None

    @property
    def loader_workers(self) -> int:
        if self.num_workers is not None:
            return self.num_workers
        return 2 if self.steps >= LOADER_MIN_STEPS else 0

    def arguments(self) -> list[str]:
        args = [
            f"--dataset.repo_id={self.repo_id}",
            f"--dataset.root={self.dataset_root}",
            "--dataset.video_backend=pyav",
            f"--output_dir={self.output_dir}",
            f"--steps={self.steps}",
            f"--save_freq={self.steps}",
            f"--log_freq={max(1, min(200, self.steps // 5))}",
            f"--batch_size={self.batch_size}",
            f"--seed={self.seed}",
            f"--num_workers={self.loader_workers}",
            "--wandb.enable=false",
            "--policy.device=cpu",
            "--policy.push_to_hub=false",
            "--use_policy_training_preset=true",
            f"--policy.optimizer_lr={self.lr}",
        ]
        policy_args = dict(self.policy_args)
        if self.init_from is not None:
            # Fine-tuning: the type comes from the checkpoint's config; a plugin must still be discovered.
            args.append(f"--policy.path={self.init_from}")
            policy_args.pop("type", None)
        else:
            policy_args.setdefault("type", "diffusion")
        args += [f"--policy.{key}={value}" for key, value in policy_args.items()]
        return args


def lerobot_train_executable() -> str:
    """The `lerobot-train` beside the running interpreter (the project's venv), else the one on PATH."""
    beside = Path(sys.executable).with_name("lerobot-train")
    if beside.exists():
        return str(beside)
    found = shutil.which("lerobot-train")
    if not found:
        raise TrainingError("lerobot-train is not installed: run `make sync`")
    return found


def run_lerobot_train(run: TrainRun, log_path: Path, threads: int = 1,
                      on_progress: Callable[[str, int, int], None] | None = None) -> Path:  # fmt: skip
    """Train; returns the final `pretrained_model` folder. The full log goes to `log_path`; `on_progress` gets
    ("lerobot-train steps", done, total) as the log shows them (see veritas_core.progress)."""
    env = dict(os.environ)
    env.update({"OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads), "HF_HUB_OFFLINE": "1"})
    log_path.parent.mkdir(parents=True, exist_ok=True)
    with log_path.open("wb") as log:
        process = subprocess.Popen([lerobot_train_executable(), *run.arguments()], stdout=log,
                                   stderr=subprocess.STDOUT, env=env)  # fmt: skip
        try:
            _follow(process, log_path, on_progress)
        finally:
            if process.poll() is None:  # this process is being interrupted: do not leave the trainer running
                process.kill()
                process.wait()
    if process.returncode != 0:
        tail = "\n".join(log_path.read_text(errors="replace").splitlines()[-25:])
        raise TrainingError(f"lerobot-train exited {process.returncode}; last lines of {log_path}:\n{tail}")
    model = run.output_dir / "checkpoints" / "last" / "pretrained_model"
    if not (model / "model.safetensors").is_file():
        raise TrainingError(f"lerobot-train finished but wrote no checkpoint at {model}")
    if on_progress:
        on_progress("lerobot-train steps", run.steps, run.steps)
    return model.resolve()


def _follow(process: subprocess.Popen, log_path: Path, on_progress) -> None:
    """Wait for `process`, reading the step counter from the new part of its log every POLL_S seconds."""
    offset = 0
    while process.poll() is None:
        time.sleep(POLL_S)
        if on_progress is None:
            continue
        with log_path.open("rb") as handle:
            handle.seek(offset)
            new = handle.read()
        offset += len(new)
        counts = STEP_COUNT.findall(new)
        if counts:
            done, total = map(int, counts[-1])
            on_progress("lerobot-train steps", done, total)
