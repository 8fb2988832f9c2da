"""Environment checks behind `veritas doctor`: what is fine, what is not, and how to fix it.

Each check is a plain function returning a `Check`; none imports Prefect (this is the library). A check that
cannot run (a missing package, a crash inside it) is reported as a failure with the exception text, never raised.
"""

from __future__ import annotations

import importlib.metadata
import os
import shutil
import sys
import tempfile
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal

from veritas_core import runtime_env
from veritas_core.render_probe import render_probe_frames

Status = Literal["ok", "warn", "fail"]
MIN_FREE_DISK_GB = 5.0  # a round writes datasets, checkpoints and MCAP logs; the CUDA torch build alone is 5 GB
WARN_FREE_DISK_GB = 20.0


@dataclass(frozen=True)
class Check:
    name: str
    status: Status
    detail: str
    fix: str = ""

    def to_dict(self) -> dict[str, str]:
        return asdict(self)


def check_python() -> Check:
    version = ".".join(map(str, sys.version_info[:3]))
    if sys.version_info[:2] == (3, 12):
        return Check("python", "ok", f"Python {version} at {sys.executable}")
    return Check(
        "python",
        "fail",
        f"Python {version}; LeRobot 0.6 needs 3.12",
        "run through `make` or `uv run` so the project's .venv (Python 3.12.1, from .python-version) is used",
    )


def check_torch_threads() -> Check:
    import torch

    threads = torch.get_num_threads()
    omp = os.environ.get("OMP_NUM_THREADS")
    cores = os.cpu_count() or 1
    detail = f"torch {torch.__version__}, {threads} intra-op threads, OMP_NUM_THREADS={omp}, {cores} cores"
    # Measured here: on 2 shared cores, 2 torch threads under load can be 20x slower than 1.
    if threads > 1 and cores <= 4:
        return Check("torch_threads", "warn", detail, "export OMP_NUM_THREADS=1 (make test does)")
    return Check("torch_threads", "ok", detail)


def check_mujoco_render(size: int = 64) -> Check:
    backend = os.environ.get("MUJOCO_GL", "(unset)")

    image, seconds = render_probe_frames(size=size, frames=3)
    if image.shape != (size, size, 3) or image.std() < 1.0:
        return Check(
            "mujoco_render",
            "fail",
            f"MUJOCO_GL={backend}: the frame came out blank",
            "install Mesa EGL (Debian libegl1 libgl1-mesa-dri) or set MUJOCO_GL=osmesa with libosmesa6",
        )
    import mujoco

    return Check(
        "mujoco_render",
        "ok",
        f"mujoco {mujoco.__version__}, MUJOCO_GL={backend}, {size}x{size} frame in {min(seconds) * 1e3:.1f} ms",
    )


def check_lerobot() -> Check:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset  # noqa: F401 - the import is the check
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy  # noqa: F401

    version = importlib.metadata.version("lerobot")
    offline = os.environ.get("HF_HUB_OFFLINE") == "1"
    home = os.environ.get("HF_LEROBOT_HOME")
    detail = f"lerobot {version}; LeRobotDataset and DiffusionPolicy import; HF_LEROBOT_HOME={home}"
    if not offline:
        return Check("lerobot", "warn", detail + "; HF_HUB_OFFLINE is not 1", "export HF_HUB_OFFLINE=1")
    return Check("lerobot", "ok", detail)


def _writable(folder: Path) -> str | None:
    """None if `folder` exists (or can be made) and a file can be written in it, else the reason."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=folder, prefix=".doctor-"):
            pass
    except OSError as exc:
        return f"{type(exc).__name__}: {exc}"
    return None


def check_prefect_home() -> Check:
    home = Path(os.environ.get("PREFECT_HOME", "~/.prefect")).expanduser()
    version = importlib.metadata.version("prefect")
    problem = _writable(home)
    if problem:
        return Check(
            "prefect_home",
            "fail",
            f"PREFECT_HOME={home} is not writable: {problem}",
            "point PREFECT_HOME at a writable folder (default: .veritas/prefect in the project)",
        )
    inside = home.resolve().is_relative_to(runtime_env.PROJECT_ROOT)
    detail = f"prefect {version}, PREFECT_HOME={home} writable"
    if not inside:
        return Check(
            "prefect_home",
            "warn",
            detail + " (outside the project)",
            "unset PREFECT_HOME to keep Prefect's database inside the project",
        )
    return Check("prefect_home", "ok", detail)


def check_data_root() -> Check:
    root = runtime_env.data_root()
    problem = _writable(root)
    if problem:
        return Check(
            "data_root", "fail", f"{root} is not writable: {problem}", "set VERITAS_DATA_ROOT to a writable folder"
        )
    return Check("data_root", "ok", f"{root} writable")


def check_free_disk() -> Check:
    root = runtime_env.data_root()
    probe = root if root.exists() else runtime_env.PROJECT_ROOT
    free_gb = shutil.disk_usage(probe).free / 1e9
    detail = f"{free_gb:.1f} GB free under {probe}"
    if free_gb < MIN_FREE_DISK_GB:
        return Check("free_disk", "fail", detail, f"free at least {MIN_FREE_DISK_GB:.0f} GB or move VERITAS_DATA_ROOT")
    if free_gb < WARN_FREE_DISK_GB:
        return Check("free_disk", "warn", detail, "a full paper-scale run needs more room")
    return Check("free_disk", "ok", detail)


CHECKS: dict[str, Callable[[], Check]] = {
    "python": check_python,
    "torch_threads": check_torch_threads,
    "mujoco_render": check_mujoco_render,
    "lerobot": check_lerobot,
    "prefect_home": check_prefect_home,
    "data_root": check_data_root,
    "free_disk": check_free_disk,
}


def run_checks(names: list[str] | None = None) -> list[Check]:
    results = []
    for name in names or list(CHECKS):
        try:
            results.append(CHECKS[name]())
        except Exception as exc:  # a check must report, never crash the doctor
            results.append(Check(name, "fail", f"{type(exc).__name__}: {exc}", "see the message; run `make sync`"))
    return results
