"""Checks over a whole data root, for after a crash: the episode store (store_check), every LeRobot dataset
under its final name (opens with `LeRobotDataset`, every Parquet file has a footer), every checkpoint (loads as a
policy), every selection and report summary (parses), and nothing half-written under a final name.

Builds happen in `.<name>.*.staging` folders and atomic writes in `.<name>.*.tmp` files (staging.py,
atomic_io.py), so a killed build may leave those behind: they are reported as warnings, never as damage, and the
next build of the same name replaces them.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

from veritas_core.data.lerobot_io import is_dataset
from veritas_core.data.store_check import Finding, Verdict, check_store, parquet_footer_problem
from veritas_core.staging import RESUME_SUFFIX


@dataclass
class RootReport(Verdict):
    root: str
    datasets: int = 0
    checkpoints: int = 0
    parquet_files: int = 0
    json_files: int = 0
    findings: list[Finding] = field(default_factory=list)

    def to_dict(self) -> dict:
        return {"root": self.root, "ok": self.ok, "datasets": self.datasets, "checkpoints": self.checkpoints,
                "parquet_files": self.parquet_files, "json_files": self.json_files,
                "findings": [asdict(f) for f in self.findings]}  # fmt: skip


# A cached step checks its output before handing it on (tasks/steps.py, `verified`) and rebuilds a missing or
# damaged one, and only it: the other steps find theirs by id. So the fix is an ordinary rerun.
RERUN = "then run the command that built it again: that step rebuilds it, every other step stays cached"
REBUILD_DATASET = f"delete the dataset folder, {RERUN}"
REBUILD_CHECKPOINT = f"delete the checkpoint folder, {RERUN}"


def _final_names(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if not p.name.startswith(".")) if folder.is_dir() else []


def _leftovers(folder: Path, report: RootReport) -> None:
    for p in sorted(folder.glob(".*.staging")) + sorted(folder.glob(".*.tmp")):
        if p.name.endswith(RESUME_SUFFIX):  # a training's checkpoints, kept on purpose (staging.resume_folder)
            what, why = "a killed training's kept checkpoints", "the next run of that step resumes from them"
        else:
            what, why = "a killed build's staging or temporary file", "the next build of that name replaces it"
        report.findings.append(Finding("warning", "leftover", str(p), what, f"harmless: {why}"))


def dataset_problem(path: str | Path) -> str | None:
    """What is wrong with a LeRobot dataset folder at a glance, or None: missing, not finalized, or a Parquet file
    without its footer (what a killed or truncated write leaves). check_datasets runs this and also opens the
    dataset with LeRobot; a cached step runs only this, which reads footers, not data."""
    path = Path(path)

    if not path.is_dir():
        return f"{path} does not exist"
    if not is_dataset(path):
        return f"{path} has no finalized LeRobot meta (meta/info.json and the episodes table)"
    for parquet in sorted(path.rglob("*.parquet")):
        problem = parquet_footer_problem(parquet)
        if problem:
            return f"{parquet}: {problem}"
    return None


def checkpoint_problem(path: str | Path) -> str | None:
    """What is wrong with a `pretrained_model` folder at a glance, or None: missing, its config or weights file
    missing, or the weights not a readable safetensors file (its header is read, not the tensors)."""
    from veritas_core.generators.lerobot_adapter import (  # lazy: it imports torch (import cost)
        CheckpointError,
        check_checkpoint,
    )

    try:
        check_checkpoint(path)
    except CheckpointError as exc:
        return str(exc)
    return None


def check_datasets(root: Path, report: RootReport) -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    folder = root / "lerobot"
    _leftovers(folder, report)
    for dataset in _final_names(folder):
        report.datasets += 1
        if not is_dataset(dataset):
            report.findings.append(Finding("error", "incomplete_dataset", str(dataset),
                                           "no LeRobot meta/info.json under a final dataset name",
                                           REBUILD_DATASET))  # fmt: skip
            continue
        for parquet in sorted(dataset.rglob("*.parquet")):
            report.parquet_files += 1
            problem = parquet_footer_problem(parquet)
            if problem:
                report.findings.append(
                    Finding(
                        "error",
                        "parquet",
                        str(parquet),
                        problem,
                        REBUILD_DATASET,
                    )
                )
        try:
            LeRobotDataset(f"local/{dataset.name}", root=dataset)
        except Exception as exc:  # any reason LeRobot cannot open it is damage to report, not to raise
            report.findings.append(
                Finding(
                    "error",
                    "lerobot_dataset",
                    str(dataset),
                    f"LeRobotDataset: {exc}",
                    REBUILD_DATASET,
                )
            )


def check_checkpoints(root: Path, report: RootReport) -> None:
    from veritas_core.generators.lerobot_adapter import LeRobotGenerator  # lazy: it imports torch (import cost)

    folder = root / "checkpoints"
    _leftovers(folder, report)
    for checkpoint in _final_names(folder):
        report.checkpoints += 1
        try:
            LeRobotGenerator(checkpoint / "pretrained_model")
        except Exception as exc:  # CheckpointError names the file; anything else is damage too
            report.findings.append(
                Finding(
                    "error",
                    "checkpoint",
                    str(checkpoint),
                    str(exc),
                    REBUILD_CHECKPOINT,
                )
            )


def check_json(root: Path, report: RootReport) -> None:
    paths = sorted((root / "selections").glob("*.json")) + sorted((root / "reports").glob("*/summary.json"))
    for path in paths:
        report.json_files += 1
        try:
            json.loads(path.read_text())
        except (OSError, ValueError) as exc:
            report.findings.append(Finding("error", "json", str(path), str(exc), "delete it; its step rewrites it"))
    for folder in {p.parent for p in paths}:
        _leftovers(folder, report)


def check_data_root(root: str | Path, *, checkpoints: bool = True) -> tuple[RootReport, dict]:
    """(the root's report, the store's report as a dict). `checkpoints=False` skips loading every policy."""
    root = Path(root)
    report = RootReport(str(root))
    store = check_store(root / "store") if (root / "store").is_dir() else None
    check_datasets(root, report)
    if checkpoints:
        check_checkpoints(root, report)
    check_json(root, report)
    return report, (store.to_dict() if store else {"ok": True, "episodes": 0, "findings": []})
