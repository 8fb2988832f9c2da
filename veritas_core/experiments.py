"""The steering experiment: base versus steered success, paired on the same layouts and sampling seeds, beside
the ceiling (the share of layouts solved by at least one of K independent unsteered runs: no selection rule among
K samples can beat it). `veritas experiment steering` runs it; every figure it prints carries its seeds, episode
counts and 95% intervals.
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

from veritas_core.stats import paired_difference, rate_with_interval
from veritas_core.store import EpisodeStore
from veritas_core.taxonomy import taxonomy


def steering_experiment(config, checkpoint: str, conditions: dict[str, str], *, base_seeds: int, steer_seeds: int,
                        root: Path, workers: int = 1, on_progress=None) -> dict:  # fmt: skip
    """The plain policy `base_seeds` times and each condition (label -> condition, see
    `flywheel.steer_settings`) `steer_seeds` times on the evaluation layouts, every repeat a batch of its own
    (cached, resumable); steered runs are paired with the plain run of the same layout and seed set."""
    from veritas_core.flywheel import batch_rows, rollouts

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


def episode_scores(store: EpisodeStore, episode_ids: list[str]) -> dict[str, list[float]]:
    """Per episode, the executed candidate's score at each decision, in decision order: what the verifier believed
    about the chunks it chose. The calibration experiment asks how well this predicts success."""
    steps = store.steps(episode_ids, columns=["decision", "chosen", "scores"]).to_pylist()
    per_episode: dict[str, dict[int, float]] = defaultdict(dict)
    for row in steps:
        if row["scores"]:
            per_episode[row["episode_id"]].setdefault(row["decision"], row["scores"][row["chosen"]])
    return {e: [d[k] for k in sorted(d)] for e, d in per_episode.items() if d}


def calibration(rows: list[dict], scores: dict[str, list[float]], bins: int = 5) -> dict:
    """How well an episode's verifier scores predict its success.

    Two episode scores: the mean over all its decisions, and the mean over its first k decisions with k the
    shortest episode's count (length-matched). The first is confounded by length: episodes that succeed early
    average fewer, differently distributed scores (the max of N draws is skewed), so even a random verifier whose
    scores ignore the chunks gets an AUROC far from 0.5 by it. The length-matched score averages the same number of
    decisions for every episode, and it is the one the reliability table bins: rescaled to [0, 1] by its range
    (verifier scores are not probabilities), equal-width bins, success rate and its 95% interval per bin."""
    import numpy as np

    from veritas_core.stats import auroc

    kept = [r for r in rows if scores.get(r["episode_id"])]
    y = [bool(r["success"]) for r in kept]
    result = {"auroc": None, "matched": None, "episodes": len(kept), "bins": []}
    if not kept:
        return result
    k = min(len(scores[r["episode_id"]]) for r in kept)
    result["auroc"] = auroc([float(np.mean(scores[r["episode_id"]])) for r in kept], y)
    s = np.array([np.mean(scores[r["episode_id"]][:k]) for r in kept])
    result["matched"] = {"decisions": k, "auroc": auroc(list(s), y)}
    span = s.max() - s.min()
    scaled = (s - s.min()) / span if span > 0 else np.zeros_like(s)
    which = np.minimum((scaled * bins).astype(int), bins - 1)
    for b in range(bins):
        members = [y[i] for i in np.flatnonzero(which == b)]
        entry = {"bin": b, "score_low": b / bins, "score_high": (b + 1) / bins, "episodes": len(members)}
        if members:
            entry |= rate_with_interval(sum(members), len(members))
        result["bins"].append(entry)
    return result


def summarise_conditions(store_root: str, evaluated: list[dict], *, calibrate: bool, bins: int = 5,
                         pairs: tuple[tuple[str, str], ...] = ()) -> dict:  # fmt: skip
    """From evaluation batch summaries (each with its condition `label`): success per task and condition,
    paired differences against "base" (when it was run) and for each (a, b) of `pairs`, and per steered condition
    the calibration of its episode scores."""
    from veritas_core.flywheel import batch_rows, paired_differences, success_table

    table = success_table(evaluated)
    ids = defaultdict(list)
    for b in evaluated:
        ids[b["label"]].append(b["batch_id"])
    # Against the plain policy, or (the rounds experiment) the first condition, which is round 1's base.
    reference = "base" if "base" in ids else next(iter(ids), None)
    differences = {f"{label} - {reference}": paired_differences(store_root, ids[reference], ids[label])
                   for label in ids if label != reference}  # fmt: skip
    differences |= {f"{a} - {b}": paired_differences(store_root, ids[b], ids[a]) for a, b in pairs
                    if a in ids and b in ids and b != reference}  # fmt: skip
    result = {"table": table, "differences": differences, "calibration": {}, "audit": {}, "efficiency": {}}
    store = EpisodeStore(store_root)
    rows_of = {label: batch_rows(store, batch_ids) for label, batch_ids in ids.items()}
    if calibrate:
        for label, rows in rows_of.items():
            if label == "base" or not rows or rows[0]["verifier"] in ("first_sample",):
                continue
            result["calibration"][label] = calibration(rows, episode_scores(store, [r["episode_id"] for r in rows]),
                                                       bins)  # fmt: skip
    result["audit"] = audit_conditions(store, rows_of)
    result["efficiency"] = efficiencies(rows_of, reference)
    result["failures"] = {label: taxonomy(rows) for label, rows in rows_of.items() if rows}
    return result


def audit_conditions(store: EpisodeStore, rows_of: dict[str, list[dict]]) -> dict[str, dict]:
    """Per audited condition (its steps carry the privileged lookahead's potentials): veritas_core.audit's
    metrics per task and overall."""
    from veritas_core.audit import audit_by_task

    out = {}
    for label, rows in rows_of.items():
        if not rows or rows[0]["n"] < 2:
            continue
        steps = store.steps([r["episode_id"] for r in rows], columns=["decision", "chosen", "scores", "oracle"])
        steps = steps.to_pylist()
        if any(s["oracle"] for s in steps):
            out[label] = audit_by_task(steps, rows)
    return out


def efficiencies(rows_of: dict[str, list[dict]], reference: str | None) -> dict[str, dict]:
    """Per condition, the share of the privileged oracle's steering gain it gets, (verifier - base) / (oracle -
    base), per task and overall, paired on episode specs; empty without an oracle_lookahead condition."""
    from veritas_core.stats import paired_efficiency

    oracle = next((label for label, rows in rows_of.items() if rows and rows[0]["verifier"] == "oracle_lookahead"),
                  None)  # fmt: skip
    if oracle is None or reference not in rows_of:
        return {}

    def by_key(rows: list[dict]) -> dict:
        return {(r["task"], r["label"], r["sample_seed"]): bool(r["success"]) for r in rows}

    base, best = by_key(rows_of[reference]), by_key(rows_of[oracle])
    out = {}
    for label, rows in rows_of.items():
        if label in (reference, oracle):
            continue
        mine = by_key(rows)
        keys = [k for k in mine if k in base and k in best]
        per_task = {}
        for task in [*sorted({k[0] for k in keys}), "overall"]:
            triples = [(base[k], mine[k], best[k]) for k in keys if task == "overall" or k[0] == task]
            per_task[task] = paired_efficiency(triples)
        out[label] = per_task
    return out
