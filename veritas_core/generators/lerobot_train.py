"""Run the real `lerobot-train` CLI on a local dataset, offline, on the CPU, and collect its checkpoint."""

from __future__ import annotations

import json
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


# A run saves a resumable checkpoint (weights, optimiser, scheduler, RNG states, step) this often, so a run
# killed mid-way (a session's end, a node's preemption) goes on from its last one: a round-3 fine-tune of the
# larger pixel policy killed at 50% here lost 20 of its 40 minutes before resuming existed. 1000 steps take about
# 4 minutes on that policy here, whose checkpoint is 9.5 MB of weights and twice that of optimiser state. Older
# checkpoints are removed as each new one lands (a SmolVLA's, with its optimiser state, is several GB).
RESUME_EVERY_STEPS = 1000

# Runs shorter than this start no loader process (TrainRun.num_workers): starting them costs about 16 s here (a
# 2-step fine-tune took 36 s with one, 19 s without).
LOADER_MIN_STEPS = 200


class TrainingError(RuntimeError):
    """lerobot-train failed; the message carries the end of its log."""


@dataclass(frozen=True)
class TrainRun:
    dataset_root: Path
    repo_id: str
    output_dir: Path  # a killed run's leftover there is resumed from or removed (run_lerobot_train)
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
    # Steps between resumable checkpoints; None: RESUME_EVERY_STEPS. A run whose saved weights are not the
    # weights it trains on (a moving average swapped in at save time) sets `steps`: it cannot resume.
    checkpoint_every: int | None = None

    @property
    def save_every(self) -> int:
        if self.loader_workers == 0:  # a run this short saves at its end only (lerobot_resume says why)
            return self.steps
        return max(1, min(self.steps, self.checkpoint_every or RESUME_EVERY_STEPS))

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
            f"--save_freq={self.save_every}",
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

    def resume_arguments(self, checkpoint: Path) -> list[str]:
        """Go on from `checkpoint` (a `checkpoints/<step>` folder of this run): LeRobot reloads the run's
        saved config, weights, optimiser, scheduler and RNG states and resumes the data order sample-exactly.
        Plugin discovery is not part of the saved config, so it is passed again."""
        plugins = [a for a in self.arguments() if a.startswith("--env.discover_packages_path=")]
        return [f"--config_path={checkpoint / 'pretrained_model' / 'train_config.json'}", "--resume=true", *plugins]


def resumable_checkpoint(output_dir: Path) -> tuple[Path, int] | None:
    """(folder, step) of the last complete checkpoint a killed run left in `output_dir`, or None. LeRobot moves
    its `last` link only after a checkpoint is fully written, so `last` never names a half-saved one."""
    last = Path(output_dir) / "checkpoints" / "last"
    step_file = last / "training_state" / "training_step.json"
    if not (step_file.is_file() and (last / "pretrained_model" / "train_config.json").is_file()):
        return None
    try:
        step = int(json.loads(step_file.read_text())["step"])
    except (ValueError, KeyError, TypeError):
        return None
    return last.resolve(), step


# what run_lerobot_train writes into a run's log when it resumes it, and what resumed_from reads back
RESUME_NOTE = "[veritas] resuming from step"
RESUMING = re.compile(re.escape(RESUME_NOTE) + r" (\d+) of")
RESUME_FAILED = "[veritas] the resume failed"


def _note(log_path: Path, line: str) -> None:
    with log_path.open("ab") as log:
        log.write(f"\n{line}\n".encode())


def resumed_from(log_path: Path) -> int | None:
    """The step the run logged at `log_path` went on from, or None where it trained from step 0."""
    text = Path(log_path).read_text(errors="replace") if Path(log_path).is_file() else ""
    found = list(RESUMING.finditer(text))
    after = found[-1].end() if found else 0
    if not found or RESUME_FAILED in text[after:]:
        return None
    return int(found[-1].group(1))


def _prune_checkpoints(output_dir: Path) -> None:
    """Keep only the checkpoint `last` names (and any newer one being written)."""
    found = resumable_checkpoint(output_dir)
    if found is None:
        return
    kept, _ = found
    for folder in (Path(output_dir) / "checkpoints").iterdir():
        if folder.is_dir() and not folder.is_symlink() and folder.name.isdigit() and int(folder.name) < int(kept.name):
            shutil.rmtree(folder, ignore_errors=True)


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
    ("lerobot-train steps", done, total) as the log shows them (see veritas_core.progress).

    Where `run.output_dir` holds a complete checkpoint that a killed run left (a caller that keeps its output
    folder across attempts: `staging.build_once(..., resumable=True)`), training goes on from it, bitwise to
    the weights an uninterrupted run makes (tests/test_export.py); a resume that fails starts over from step 0.
    Anything else in `run.output_dir` is a killed run's leftover from before its first checkpoint: removed."""
    env = dict(os.environ)
    env.update({"OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads), "HF_HUB_OFFLINE": "1"})
    log_path.parent.mkdir(parents=True, exist_ok=True)
    found = resumable_checkpoint(run.output_dir)
    if found is None and run.output_dir.exists():
        shutil.rmtree(run.output_dir)
    if found is not None and found[1] < run.steps:  # at run.steps: killed after its last save, before collected
        _note(log_path, f"{RESUME_NOTE} {found[1]} of {run.steps} ({found[0]})")
        resume = [sys.executable, "-m", "veritas_core.generators.lerobot_resume", *run.resume_arguments(found[0])]
        if _train(resume, run.output_dir, log_path, env, _counted_from(on_progress, found[1], run.steps)) != 0:
            _note(log_path, f"{RESUME_FAILED}: training again from step 0")
            shutil.rmtree(run.output_dir, ignore_errors=True)
            found = None
    if found is None:
        status = _train([lerobot_train_executable(), *run.arguments()], run.output_dir, log_path, env, on_progress)
        if status != 0:
            tail = "\n".join(log_path.read_text(errors="replace").splitlines()[-25:])
            raise TrainingError(f"lerobot-train exited {status}; last lines of {log_path}:\n{tail}")
    model = run.output_dir / "checkpoints" / "last" / "pretrained_model"
    if not (model / "model.safetensors").is_file():
        raise TrainingError(f"lerobot-train finished but wrote no checkpoint at {model}")
    if on_progress:
        on_progress("lerobot-train steps", run.steps, run.steps)
    return model.resolve()


def _counted_from(on_progress, start: int, total: int):
    """A resumed run's bar counts the steps left; they are reported as steps of the whole run."""
    if on_progress is None:
        return None
    return lambda what, done, _left: on_progress(what, start + done, total)


def _train(command: list[str], output_dir: Path, log_path: Path, env: dict, on_progress) -> int:
    """One lerobot-train process, its output appended to `log_path`; its exit status."""
    with log_path.open("ab") as log:
        process = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, env=env)
        try:
            _follow(process, output_dir, log_path, on_progress)
        finally:
            if process.poll() is None:  # this process is being interrupted: do not leave the trainer running
                process.kill()
                process.wait()
    return process.returncode


def _follow(process: subprocess.Popen, output_dir: Path, log_path: Path, on_progress) -> None:
    """Wait for `process`, reading the step counter from the new part of its log and pruning superseded
    checkpoints every POLL_S seconds."""
    offset = log_path.stat().st_size if log_path.exists() else 0
    while process.poll() is None:
        time.sleep(POLL_S)
        _prune_checkpoints(output_dir)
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
    _prune_checkpoints(output_dir)
