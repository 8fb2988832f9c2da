"""What rendering only the frames an evaluation reads saves (evaluate.frames): the same evaluation episodes (plain
policy, one task, in this process) run with every frame rendered and stored, then with the decisions' frames
only, alternating, `rounds` times. Reported: the batch wall time of each (median), the ratio decisions /
every_step, and whether the two ran the same episodes (success, length and every executed action)."""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path


def run(checkpoint: str, episodes: int = 6, task: str = "carrot_on_plate", rounds: int = 3,
        exec_horizon: int = 4) -> dict:  # fmt: skip
    from veritas_core.data.store import EpisodeStore
    from veritas_core.steering.batch import SteerSettings, run_batch
    from veritas_core.steering.specs import evaluation_episodes

    specs = evaluation_episodes(task, episodes, 1_000_000)
    walls: dict[str, list[float]] = {"every_step": [], "decisions": []}
    outcomes: dict[str, list] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(rounds):
            for frames in ("every_step", "decisions") if r % 2 == 0 else ("decisions", "every_step"):
                settings = SteerSettings(checkpoint, 1, exec_horizon, "first_sample", {}, {"kind": "offline"},
                                         mcap_dir=str(Path(tmp) / "mcap"), meta={"round": 0, "split": "bench"},
                                         frames=frames)  # fmt: skip
                store = EpisodeStore(Path(tmp) / f"store-{frames}-{r}")
                start = time.perf_counter()
                _, rows = run_batch(settings, specs, store, workers=0, per_job=episodes)
                walls[frames].append(time.perf_counter() - start)
                steps = store.steps([row["episode_id"] for row in rows], columns=["action"])  # (episode, t) order
                outcomes[frames] = (sorted((row["label"], row["success"], row["length"]) for row in rows),
                                    steps.column("action").to_pylist())  # fmt: skip
    medians = {k: statistics.median(v) for k, v in walls.items()}
    return {"benchmark": "frames", "checkpoint": checkpoint, "task": task, "episodes": episodes, "rounds": rounds,
            "exec_horizon": exec_horizon, "wall_s": walls, "median_wall_s": medians,
            "ratio_decisions_over_every_step": medians["decisions"] / medians["every_step"],
            "same_episodes": outcomes["every_step"] == outcomes["decisions"]}  # fmt: skip
