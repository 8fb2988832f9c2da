"""The steering experiment: base versus steered success, paired on the same layouts and sampling seeds, beside
the ceiling (the share of layouts solved by at least one of K independent unsteered runs: no selection rule among
K samples can beat it). `veritas experiment steering` runs it; every figure it prints carries its seeds, episode
counts and 95% intervals.
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

from veritas_core.batch import SteerSettings, run_batch
from veritas_core.rollout import evaluation_episodes
from veritas_core.stats import paired_difference, rate_with_interval
from veritas_core.store import EpisodeStore


def steering_experiment(
    checkpoint: str,
    tasks: tuple[str, ...],
    *,
    episodes_per_task: int,
    first_seed: int,
    base_seeds: int,
    steer_seeds: int,
    n: int,
    exec_horizon: int,
    verifiers: dict[str, tuple[str, dict]],  # label -> (registry name, params)
    store_root: Path,
    planner: dict,
    noise_scale: float = 1.0,
    image_size: int = 128,
    workers: int = 2,
    per_job: int = 25,
    on_progress=None,
) -> dict:
    if steer_seeds > base_seeds:
        raise ValueError("steer_seeds must be <= base_seeds: every steered run needs its paired base run")
    store = EpisodeStore(store_root)

    def batch(label: str, verifier: str, params: dict, seeds: int, n_samples: int) -> list[dict]:
        specs = [s for task in tasks for k in range(seeds)
                 for s in evaluation_episodes(task, episodes_per_task, first_seed, sample_seed=k * 1_000)]  # fmt: skip
        settings = SteerSettings(checkpoint, n_samples, exec_horizon, verifier, params, planner, noise_scale,
                                 image_size, None, {"split": f"experiment/{label}", "round": 0})  # fmt: skip
        _, rows = run_batch(settings, specs, store, workers=workers, per_job=per_job, on_progress=on_progress)
        for r in rows:
            r["condition"] = label
        return rows

    base = batch("base", "first_sample", {}, base_seeds, 1)
    steered = {label: batch(label, name, params, steer_seeds, n) for label, (name, params) in verifiers.items()}

    def key(r: dict) -> tuple:
        return (r["task"], r["label"], r["sample_seed"])

    base_by_key = {key(r): r["success"] for r in base}
    report: dict = {
        "checkpoint": checkpoint, "episodes_per_task": episodes_per_task, "first_seed": first_seed,
        "base_seeds": base_seeds, "steer_seeds": steer_seeds, "n": n, "exec_horizon": exec_horizon,
        "noise_scale": noise_scale, "verifiers": {k: {"name": v[0], "params": v[1]} for k, v in verifiers.items()},
        "store": str(store_root), "store_version": store.version(), "tasks": {},
    }  # fmt: skip
    for task in (*tasks, "overall"):

        def mine(rows: list[dict], task: str = task) -> list[dict]:
            return [r for r in rows if task == "overall" or r["task"] == task]

        b = mine(base)
        b_paired = [r for r in b if r["sample_seed"] // 1_000 < steer_seeds]
        by_layout = defaultdict(list)
        for r in b:
            by_layout[(r["task"], r["label"])].append(r["success"])
        ceiling_k = min(n, base_seeds)
        solved = sum(any(v[:ceiling_k]) for v in by_layout.values())
        entry = {
            "base": rate_with_interval(sum(r["success"] for r in b), len(b)),
            "base_paired_seeds": rate_with_interval(sum(r["success"] for r in b_paired), len(b_paired)),
            f"ceiling_any_of_{ceiling_k}": rate_with_interval(solved, len(by_layout)),
        }
        for label, rows in steered.items():
            s = mine(rows)
            pairs = [(base_by_key[key(r)], r["success"]) for r in s]
            entry[label] = rate_with_interval(sum(r["success"] for r in s), len(s))
            entry[f"{label}_minus_base_paired"] = paired_difference(pairs)
            entry[f"{label}_trace_complete"] = sum(r["verifier_complete"] for r in s) / max(len(s), 1)
        report["tasks"][task] = entry
    return report
