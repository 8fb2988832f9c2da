"""Effective control rate of steered rollouts: environment steps per second with everything included (worker
start-up, checkpoint loading, planning, sampling, verifying, physics, rendering, MCAP and store commits), at N = 1
and N = 8, for 1 and 2 spawned workers, on the same layouts. Conditions run one after another; the 2/1 worker
ratio is reported per N, and the steered (N = 8) over plain (N = 1) ratio per worker count."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path


def run(checkpoint: str, episodes: int = 8, task: str = "carrot_on_plate", exec_horizon: int = 4,
        verifier: str = "veritas", params: dict | None = None, data_root: str | None = None) -> dict:  # fmt: skip
    """`verifier` with `params` steers the N = 8 runs (a learned verifier's model relative to `data_root`)."""
    from veritas_core.data.store import EpisodeStore
    from veritas_core.steering.batch import SteerSettings, run_batch
    from veritas_core.steering.specs import collection_episodes

    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        for n in (1, 8):
            for workers in (1, 2):
                meta = {"round": 0, "split": "bench"}
                name, kwargs = (verifier, params or {}) if n > 1 else ("first_sample", {})
                settings = SteerSettings(checkpoint, n, exec_horizon, name, kwargs, {"kind": "offline"},
                                         mcap_dir=str(Path(tmp) / "mcap"), meta=meta, data_root=data_root)  # fmt: skip
                store = EpisodeStore(Path(tmp) / f"store-{n}-{workers}")
                specs = collection_episodes(task, episodes, 900_000)
                start = time.perf_counter()
                _, rows = run_batch(settings, specs, store, workers=workers, per_job=max(1, episodes // 2))
                wall = time.perf_counter() - start
                steps = sum(r["length"] for r in rows)
                parts = {k: sum(r[k] for r in rows) for k in ("reset_s", "sample_s", "verify_s", "act_s", "render_s")}
                # steps_per_s: the batch's wall clock, start-up included (spawn, imports, checkpoint loading,
                # about 10 s per worker here); in_episode: one process's rate inside episodes.
                results[f"n{n}_w{workers}"] = {"n": n, "workers": workers, "episodes": len(rows), "env_steps": steps,
                                               "wall_s": wall, "steps_per_s": steps / wall,
                                               "in_episode_steps_per_s_per_worker": steps / sum(parts.values()),
                                               "seconds_in": parts}  # fmt: skip
    for n in (1, 8):
        results[f"n{n}_ratio_2w_over_1w"] = results[f"n{n}_w2"]["steps_per_s"] / results[f"n{n}_w1"]["steps_per_s"]
    for workers in (1, 2):  # what steering costs the control rate, measured beside the plain policy
        results[f"w{workers}_ratio_steered_over_plain"] = (results[f"n8_w{workers}"]["steps_per_s"]
                                                           / results[f"n1_w{workers}"]["steps_per_s"])  # fmt: skip
    return {"benchmark": "steer", "checkpoint": checkpoint, "task": task, "exec_horizon": exec_horizon,
            "verifier": verifier, "params": params or {}, "results": results}  # fmt: skip
