"""What camera frames cost a LeRobot dataset: the same stored episodes exported with no frames, PNG frames in the
Parquet files, and AV1 video, side by side. Per mode: export time, disk per episode, and the time LeRobot takes to
hand a training loop one frame (`LeRobotDataset[i]` at random indices, as lerobot-train's sampler asks), with the
ratios against the frameless dataset measured in the same run. This decides whether a training run that does not
read the camera (the embedded policy's fine-tune) can read a dataset that carries it.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks.stats import summarize_seconds

MODES = ("none", "image", "video")


def _size_mb(folder: Path) -> float:
    return sum(p.stat().st_size for p in folder.rglob("*") if p.is_file()) / 2**20


def run(store_root: str, checkpoint: str, episodes: int = 8, reads: int = 200, seed: int = 0) -> dict:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from veritas_core.data.export import export_lerobot
    from veritas_core.data.selection import Selection
    from veritas_core.data.store import EpisodeStore
    from veritas_core.generators.lerobot_adapter import find_encoder

    store = EpisodeStore(store_root)
    version = store.version()
    ids = sorted(store.episodes(version, frames=False).column("episode_id").to_pylist())
    if not ids:
        raise ValueError(f"{store_root} holds no episodes to export")
    chosen = tuple(sorted(np.random.default_rng(seed).choice(ids, size=min(episodes, len(ids)), replace=False)))
    selection = Selection(f"bench-{len(chosen)}-{seed}", version, "bench", {}, chosen)
    encoder = find_encoder(Path(checkpoint))[0]
    if encoder is None:
        raise ValueError(f"{checkpoint} has no feature encoder to export with")
    out: dict[str, dict] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for mode in MODES:  # one after another: each export is one long call, not a loop to interleave
            start = time.perf_counter()
            path = export_lerobot(store, selection, encoder, Path(tmp), images=mode)
            seconds = time.perf_counter() - start
            dataset = LeRobotDataset(f"local/{path.name}", root=path, video_backend="pyav")
            frames = dataset.meta.total_frames
            order = np.random.default_rng(seed).integers(0, frames, size=reads)
            dataset[int(order[0])]  # warm-up: the first read opens the files
            read_s = []
            for i in order:
                t = time.perf_counter()
                dataset[int(i)]
                read_s.append(time.perf_counter() - t)
            out[mode] = {"export_s": seconds, "frames": frames, "episodes": len(chosen),
                         "export_ms_per_frame": seconds / frames * 1e3, "disk_mb": _size_mb(path),
                         "disk_kb_per_episode": _size_mb(path) * 1024 / len(chosen),
                         "read": summarize_seconds(read_s)}  # fmt: skip
    base = out["none"]
    ratios = {mode: {"export": out[mode]["export_s"] / base["export_s"],
                     "disk": out[mode]["disk_mb"] / base["disk_mb"],
                     "read": out[mode]["read"]["median_ms"] / base["read"]["median_ms"]}
              for mode in MODES if mode != "none"}  # fmt: skip
    return {"benchmark": "export", "store": str(store_root), "store_version": version, "checkpoint": str(checkpoint),
            "reads": reads, "modes": out, "ratios_over_none": ratios}  # fmt: skip
