"""Where runs keep their state, and the process environment they need.

Prefect, Hugging Face / LeRobot, torch and matplotlib all default to folders in the user's home. Runs of this
project keep that state inside the project instead (`.veritas/` beside the code, data under `datasets/`), so a
checkout is self-contained and two checkouts never share a Prefect database or a dataset cache.

`apply_project_env()` must run before `prefect`, `mujoco` or `lerobot` are imported: each reads its settings once
at import time. The `veritas` CLI and the test suite (tests/conftest.py) call it first thing.
"""

from __future__ import annotations

import os
from pathlib import Path

PROJECT_ROOT = Path(__file__).resolve().parents[1]


def state_dir() -> Path:
    """Tool homes (Prefect DB, HF cache, torch hub, matplotlib cache)."""
    return Path(os.environ.get("VERITAS_STATE_DIR", PROJECT_ROOT / ".veritas"))


def data_root() -> Path:
    """Default root for everything runs produce: episode stores, LeRobot datasets, checkpoints, reports."""
    return Path(os.environ.get("VERITAS_DATA_ROOT", PROJECT_ROOT / "datasets"))


def project_env_defaults() -> dict[str, str]:
    state = state_dir()
    return {
        "VERITAS_STATE_DIR": str(state),
        "VERITAS_DATA_ROOT": str(data_root()),
        "PREFECT_HOME": str(state / "prefect"),
        # No internet here or on most robot boxes: never phone home, never wait for it.
        "PREFECT_SERVER_ANALYTICS_ENABLED": "false",
        "PREFECT_SERVER_UI_SHOW_PROMOTIONAL_CONTENT": "false",
        # The temporary server takes 10-13 s on a cold SQLite DB on 2 busy cores; the default 20 s is too tight.
        "PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS": "90",
        "HF_HOME": str(state / "huggingface"),
        "HF_LEROBOT_HOME": str(state / "huggingface" / "lerobot"),
        # Nothing may be fetched from a hub at run time: fail loudly instead of trying.
        "HF_HUB_OFFLINE": "1",
        "HF_DATASETS_OFFLINE": "1",
        # HF datasets draws a "Map:" bar for every split and every episode LeRobot loads: dozens of lines per step
        # that say nothing; our own progress lines say what a step is doing.
        "HF_DATASETS_DISABLE_PROGRESS_BARS": "1",
        "TORCH_HOME": str(state / "torch"),
        "MPLCONFIGDIR": str(state / "matplotlib"),
        # Offscreen rendering with Mesa (llvmpipe on CPU); unset, MuJoCo tries GLFW and fails without a display.
        "MUJOCO_GL": "egl",
        # The AV1 encoder behind video exports prints about 20 banner lines per episode (400 in one demo round):
        # errors only.
        "SVT_LOG": "1",
    }


def apply_project_env(environ: dict[str, str] | None = None) -> dict[str, str]:
    """Fill in the project defaults without overriding anything the user set. Returns what was set."""
    env = os.environ if environ is None else environ
    if environ is None:
        _quiet_library_noise()
    applied = {}
    for key, value in project_env_defaults().items():
        if key not in env:
            env[key] = value
            applied[key] = value
    if environ is None:
        # Prefect creates its home without parents: on a fresh checkout (no .veritas/ yet) it warns, and its
        # temporary server then cannot open its SQLite file and the first flow fails.
        Path(env["PREFECT_HOME"]).mkdir(parents=True, exist_ok=True)
    return applied


def _quiet_library_noise() -> None:
    """LeRobot probes torchcodec when a dataset opens and, where its FFmpeg libraries are missing, logs a warning
    holding four pages of loader tracebacks before falling back to pyav. Our datasets hold no video, so the
    probe's outcome never matters here; keep its warning out of `make demo`'s output unless a user configured
    that logger themselves."""
    import logging
    import warnings

    # LeRobot re-enables HF datasets' progress bars on every load; with them disabled (above) datasets warns
    # each time instead. The bars stay off, the warning says nothing a user can act on.
    warnings.filterwarnings("ignore", message="Cannot enable progress bars", category=UserWarning)
    probe = logging.getLogger("lerobot.utils.import_utils")
    if probe.level == logging.NOTSET:
        probe.setLevel(logging.ERROR)
    # Some LeRobot modules call logging.info() at import; with no handler on the root logger that installs
    # Python's default one (basicConfig), and every Prefect log line then prints a second time, or instead of
    # Prefect's own format, as "INFO:prefect.task_runs:...". A do-nothing root handler keeps the root unconfigured
    # for whoever configures it (Prefect, a user's logging setup).
    root = logging.getLogger()
    if not root.handlers:
        root.addHandler(logging.NullHandler())
    _keep_libav_routed()


def _keep_libav_routed() -> None:
    """LeRobot's video encoder sets the "libav" logger to WARNING while it encodes, then calls PyAV's
    `restore_default_callback()`, which hands libav's log back to libav's own stderr printer at INFO: every MP4
    written after the first prints "Starting second pass: moving the moov atom to the beginning of the file" (21
    lines in one `make demo`). Route libav through Python's logging at warnings and keep it routed, so its warnings
    and errors still reach the log and its progress chatter does not."""
    try:
        import av.logging
    except ImportError:  # PyAV comes with lerobot; without it nothing writes video
        return
    av.logging.set_level(av.logging.WARNING)
    av.logging.restore_default_callback = lambda: None
