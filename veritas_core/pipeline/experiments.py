"""The steering experiment: base versus steered success, paired on the same layouts and sampling seeds, beside
the ceiling (the share of layouts solved by at least one of K independent unsteered runs: no selection rule among
K samples can beat it). `veritas experiment steering` runs it; every figure it prints carries its seeds, episode
counts and 95% intervals.
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

from veritas_core.analysis.stats import paired_difference, rate_with_interval
from veritas_core.data.store import EpisodeStore, batch_rows
from veritas_core.pipeline.flywheel import rollouts


def steering_experiment(config, checkpoint: str, conditions: dict[str, str], *, base_seeds: int, steer_seeds: int,
                        root: Path, workers: int = 1, on_progress=None) -> dict:  # fmt: skip
    """The plain policy `base_seeds` times and each condition (label -> condition, see
    `steering.conditions.steer_settings`) `steer_seeds` times on the evaluation layouts, every repeat a batch of its own
    (cached, resumable); steered runs are paired with the plain run of the same layout and seed set."""
    if steer_seeds > base_seeds:
        raise ValueError("steer_seeds must be <= base_seeds: every steered run needs its paired base run")
    tasks = config.sim.tasks

    def runs(label: str, condition: str, repeats: int) -> list[dict]:
        rows = []
        for task in tasks:
            for k in range(repeats):
                batch = rollouts(config, checkpoint, task, purpose="eval", condition=condition, round_k=0, root=root,
                                 workers=workers, repeat=k, on_progress=on_progress)  # fmt: skip
                rows += [r | {"condition": label, "repeat": k} for r in batch_rows(EpisodeStore(batch["store"]),
                                                                                  [batch["batch_id"]])]  # fmt: skip
        return rows

    base = runs("base", "base", base_seeds)
    steered = {label: runs(label, condition, steer_seeds) for label, condition in conditions.items()}
    store = EpisodeStore(Path(root) / "store")

    def key(r: dict) -> tuple:
        return (r["task"], r["label"], r["sample_seed"])

    base_by_key = {key(r): r["success"] for r in base}
    report: dict = {
        "checkpoint": checkpoint, "episodes_per_task": config.evaluate.episodes_per_task,
        "first_seed": config.evaluate.seed, "base_seeds": base_seeds, "steer_seeds": steer_seeds,
        "n": config.steer.n, "exec_horizon": config.steer.exec_horizon, "noise_scale": config.generator.noise_scale,
        "conditions": dict(conditions), "store": str(store.root), "store_version": store.version(), "tasks": {},
    }  # fmt: skip
    for task in (*tasks, "overall"):

        def mine(rows: list[dict], task: str = task) -> list[dict]:
            return [r for r in rows if task == "overall" or r["task"] == task]

        b = mine(base)
        b_paired = [r for r in b if r["repeat"] < steer_seeds]
        by_layout = defaultdict(list)
        for r in b:
            by_layout[(r["task"], r["label"])].append(r["success"])
        ceiling_k = min(config.steer.n, base_seeds)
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
