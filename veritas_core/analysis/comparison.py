"""Reading evaluation batches side by side: success tables, paired differences, calibration of episode scores,
the privileged audit and efficiency per condition, and the failure taxonomy."""

from __future__ import annotations

from collections import defaultdict

from veritas_core.analysis.audit import audit_by_task
from veritas_core.analysis.stats import auroc, paired_difference, paired_efficiency, rate_with_interval
from veritas_core.analysis.taxonomy import taxonomy
from veritas_core.data.store import EpisodeStore, batch_rows


def success_table(batches: list[dict]) -> dict[str, dict[str, dict]]:
    """condition label -> task -> rate with interval (plus "overall"), from batch summaries."""
    table: dict[str, dict[str, dict]] = {}
    for b in batches:
        table.setdefault(b["label"], {})[b["task"]] = {k: b[k] for k in ("successes", "trials", "rate",
                                                                          "ci95_low", "ci95_high")}  # fmt: skip
    for rows in table.values():
        wins, trials = sum(r["successes"] for r in rows.values()), sum(r["trials"] for r in rows.values())
        rows["overall"] = rate_with_interval(wins, trials)
    return table


def paired_differences(store_root: str, a: list[str], b: list[str]) -> dict[str, dict]:
    """Per task (and overall): success(b) - success(a) over episodes paired by layout and sampling seed."""
    store = EpisodeStore(store_root)
    return differences_of_rows(batch_rows(store, a), batch_rows(store, b))


def differences_of_rows(a_rows: list[dict], b_rows: list[dict]) -> dict[str, dict]:
    """paired_differences over episode rows already read. Pairs are taken in (task, layout, seed) order, not the
    store's row order: the bootstrap resamples pair indices, so the order is part of the interval, and a store
    that grew other batches in between (or a comparison of more conditions) must give the same interval."""

    def key(r: dict) -> tuple:
        return r["task"], r["label"], r["sample_seed"]

    left, right = {key(r): r for r in a_rows}, {key(r): r for r in b_rows}
    pairs: dict[str, list] = {}
    for k in sorted(left):
        row, match = left[k], right.get(k)
        if match is not None:
            pairs.setdefault(row["task"], []).append((row["success"], match["success"]))
    out = {task: paired_difference(p) for task, p in pairs.items()}
    if pairs:
        out["overall"] = paired_difference([p for ps in pairs.values() for p in ps])
    return out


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
    """Per audited condition (its steps carry the privileged lookahead's potentials): veritas_core.analysis.audit's
    metrics per task and overall."""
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
