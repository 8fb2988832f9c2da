"""How well a verifier's choices agree with a perfect short-horizon judge: metrics over audited episodes.

An audited episode (`verifier.audit`, simulation only) logs at every decision the verifier's scores of the N
candidates, the chosen index, and the privileged lookahead's potential of each candidate (envs/tabletop/
potential.py). From those, per verifier:
- `kendall_tau`: rank agreement (tau-b) of the scores with the potentials, averaged over decisions where the
  potentials differ (0 where the verifier scores every candidate the same: it cannot tell them apart);
- `argmax_agreement`: the chosen candidate is one the oracle would pick (a top potential), beside the share a
  uniform random choice would get on the same decisions (`argmax_agreement_random`);
- at stage-deciding decisions (the candidates reach different stages: grasp made or not, released into success
  or not): `stage_pick_rate`, the chosen candidate reaches the best stage (random: `stage_pick_rate_random`), and
  `stage_pair_accuracy`, over candidate pairs in different stages, the share the scores order right (ties
  count half; random 0.5);
- `tied_decisions`: the top score is shared (the tie goes to the lowest index: the plain policy's sample);
  `all_tied_decisions`: every candidate scores the same;
- `regret`: mean potential lost against the oracle's pick;
- `trace_complete_among_failures`: failed episodes whose verifier called its trace complete.
The steering gain's share of the oracle's (`efficiency`) needs success rates and is computed in the experiment
summary (veritas_core/analysis/comparison.py).
"""

from __future__ import annotations

import json
from collections import defaultdict

import numpy as np

from veritas_core.envs.tabletop.potential import stage_of
from veritas_core.images import decode_png
from veritas_core.planning.planners import PlanningFrame
from veritas_core.planning.trace import Plan, PlanRejected
from veritas_core.steering.episode import select_best
from veritas_core.verifiers.base import ExecutedStep, VerifierContext


def _finite(values) -> np.ndarray:
    """Non-finite values (a candidate that could not run: -inf) below every finite one, so comparisons hold."""
    v = np.asarray(values, dtype=float)
    ok = np.isfinite(v)
    floor = (v[ok].min() if ok.any() else 0.0) - 1.0
    return np.where(ok, v, floor)


def kendall_tau_b(x: np.ndarray, y: np.ndarray) -> float | None:
    """Kendall's tau-b of two (N,) arrays (ties handled); None when either is constant."""
    x, y = _finite(x), _finite(y)
    i, j = np.triu_indices(len(x), k=1)
    dx, dy = np.sign(x[i] - x[j]), np.sign(y[i] - y[j])
    tied_x, tied_y = (dx == 0).sum(), (dy == 0).sum()
    pairs = len(i)
    denominator = np.sqrt(float(pairs - tied_x) * float(pairs - tied_y))
    if denominator == 0:
        return None
    return float((dx * dy).sum() / denominator)


def audited_decisions(steps: list[dict]) -> list[dict]:
    """One entry per audited decision (episode_id, decision, scores, oracle, chosen) from step rows."""
    seen, out = set(), []
    for row in steps:
        key = (row["episode_id"], row["decision"])
        if key in seen or not row.get("oracle") or not row.get("scores"):
            continue
        seen.add(key)
        out.append({"episode_id": row["episode_id"], "decision": row["decision"], "chosen": row["chosen"],
                    "scores": np.asarray(row["scores"], dtype=float),
                    "oracle": np.asarray(row["oracle"], dtype=float)})  # fmt: skip
    return out


def _top(values: np.ndarray, tolerance: float = 1e-9) -> np.ndarray:
    finite = np.where(np.isfinite(values), values, -np.inf)
    return finite >= finite.max() - tolerance


def decision_metrics(d: dict) -> dict:
    """The per-decision quantities the summary averages."""
    scores, oracle, chosen = _finite(d["scores"]), d["oracle"], int(d["chosen"])
    n = len(scores)
    best = _top(oracle)
    stages = stage_of(_finite(oracle))
    top_scores = _top(scores)
    # Rank agreement where the oracle tells the candidates apart; a verifier that cannot (all its scores equal,
    # the paper form once its trace completes) agrees no better than chance there: tau 0, not left out.
    varied = n > 1 and np.ptp(_finite(oracle)) > 0
    tau = (kendall_tau_b(scores, oracle) if np.ptp(scores) > 0 else 0.0) if varied else None
    finite = oracle[np.isfinite(oracle)]
    regret = float(finite.max() - oracle[chosen]) if len(finite) and np.isfinite(oracle[chosen]) else None
    out = {"n": n, "tau": tau, "agree": bool(best[chosen]), "agree_random": float(best.mean()),
           "tied": bool(top_scores.sum() > 1), "all_tied": bool(top_scores.all()) and n > 1,
           "regret": regret}  # fmt: skip
    if len(finite) == n and n > 1:  # the choice's potential over a random pick's, and the best pick's over it
        out["gain"], out["headroom"] = float(oracle[chosen] - finite.mean()), float(finite.max() - finite.mean())
    if n > 1 and stages.min() != stages.max():
        top_stage = stages == stages.max()
        out["stage_pick"] = bool(top_stage[chosen])
        out["stage_pick_random"] = float(top_stage.mean())
        i, j = np.triu_indices(n, k=1)
        differ = stages[i] != stages[j]
        right = np.sign(scores[i] - scores[j]) * np.sign(stages[i] - stages[j])
        out["stage_pairs"] = int(differ.sum())
        out["stage_pairs_right"] = float(((right[differ] > 0) + 0.5 * (right[differ] == 0)).sum())
    return out


def _mean(values: list) -> float | None:
    values = [v for v in values if v is not None]
    return float(np.mean(values)) if values else None


def _episode_bootstrap(episode_ids: list[str], values: list, resamples: int = 2000, seed: int = 0):
    """95% percentile interval of the mean of per-decision `values`, resampling whole episodes (decisions of one
    episode are not independent); (None, None) without values."""
    groups: dict[str, list[float]] = defaultdict(list)
    for e, v in zip(episode_ids, values, strict=True):
        if v is not None:
            groups[e].append(v)
    if not groups:
        return None, None
    sums = np.array([sum(g) for g in groups.values()])
    counts = np.array([len(g) for g in groups.values()])
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(sums), (resamples, len(sums)))
    means = sums[idx].sum(axis=1) / counts[idx].sum(axis=1)
    low, high = np.percentile(means, [2.5, 97.5])
    return float(low), float(high)


def audit_metrics(steps: list[dict], episodes: list[dict] | None = None) -> dict:
    """The summary over every audited decision of `steps` (and the trace-complete share over `episodes`)."""
    decisions = audited_decisions(steps)
    per = [decision_metrics(d) for d in decisions]
    deciding = [m for m in per if "stage_pick" in m]
    pairs = sum(m["stage_pairs"] for m in deciding)
    low, high = _episode_bootstrap([d["episode_id"] for d in decisions], [m["tau"] for m in per])
    result = {
        "decisions": len(per),
        "kendall_tau": _mean([m["tau"] for m in per]),
        "kendall_tau_ci95": [low, high],
        "argmax_agreement": _mean([float(m["agree"]) for m in per]),
        "argmax_agreement_random": _mean([m["agree_random"] for m in per]),
        "stage_deciding_decisions": len(deciding),
        "stage_pick_rate": _mean([float(m["stage_pick"]) for m in deciding]),
        "stage_pick_rate_random": _mean([m["stage_pick_random"] for m in deciding]),
        "stage_pair_accuracy": sum(m["stage_pairs_right"] for m in deciding) / pairs if pairs else None,
        "tied_decisions": _mean([float(m["tied"]) for m in per]),
        "all_tied_decisions": _mean([float(m["all_tied"]) for m in per]),
        "regret": _mean([m["regret"] for m in per]),
        # the share of the lookahead's headroom over a random pick that the choices took, over all decisions
        # (a ratio of sums: decisions where the candidates hardly differ weigh little)
        "selection_efficiency": (sum(m["gain"] for m in per if "gain" in m) / headroom
                                 if (headroom := sum(m["headroom"] for m in per if "gain" in m)) > 0 else None),
    }  # fmt: skip
    if episodes is not None:
        failures = [e for e in episodes if not e["success"]]
        result["trace_complete_among_failures"] = (
            sum(bool(e["verifier_complete"]) for e in failures) / len(failures) if failures else None
        )
    return result


def audit_by_task(steps: list[dict], episodes: list[dict]) -> dict[str, dict]:
    """audit_metrics per task and "overall"."""
    task_of = {e["episode_id"]: e["task"] for e in episodes}
    grouped: dict[str, list[dict]] = defaultdict(list)
    for row in steps:
        grouped[task_of.get(row["episode_id"], "?")].append(row)
    out = {task: audit_metrics(rows, [e for e in episodes if e["task"] == task]) for task, rows in grouped.items()}
    out["overall"] = audit_metrics(steps, episodes)
    return out


def efficiency(verifier_rate: float, base_rate: float, oracle_rate: float) -> float | None:
    """(verifier - base) / (oracle - base): the share of the oracle's steering gain a verifier gets (None when
    the oracle gains nothing)."""
    gain = oracle_rate - base_rate
    return (verifier_rate - base_rate) / gain if gain > 1e-9 else None


# --- offline replay: any verifier on logged candidates -----------------------------------------------------------


def replay_scores(store, episode_ids: list[str], make, camera_of, planner=None, version: int | None = None):
    """Score logged decisions again with another verifier, offline: per audited episode, `make()` builds the
    verifier, it is reset on the logged first frame (planned by `planner` when the episode has no plan), scores
    each decision's logged candidates, and observes the steps that were executed. The trajectory is the logged
    one (not the replayed verifier's choices), so this measures ranking agreement with the oracle, not success.
    Returns step-like rows (episode_id, decision, scores, oracle, chosen = the replayed argmax) for
    `audit_metrics`. `camera_of(task)` gives the verifier camera of a task."""
    episodes = {r["episode_id"]: r for r in store.episodes(version, frames=False).to_pylist()}
    columns = ["decision", "state", "action", "frame_png", "candidates", "oracle"]
    steps = store.steps(list(episode_ids), version, columns=columns).to_pylist()
    by_episode: dict[str, list[dict]] = defaultdict(list)
    for row in steps:
        by_episode[row["episode_id"]].append(row)
    out = []
    for episode_id, rows in by_episode.items():
        if not rows or rows[0]["oracle"] is None or rows[0]["candidates"] is None:
            continue
        episode = episodes[episode_id]
        camera = camera_of(episode["task"])
        horizon = int(episode["exec_horizon"])
        first = decode_png(rows[0]["frame_png"])
        state0 = np.asarray(rows[0]["state"], dtype=float)
        verifier = make()
        if verifier.privileged:
            raise ValueError(f"{verifier.name} reads the live simulator: it cannot be replayed on logged decisions")
        plan = Plan.from_dict(json.loads(episode["plan_json"])) if episode.get("plan_json") else None
        if plan is None and planner is not None and verifier.needs_plan:
            try:
                plan = planner.plan(PlanningFrame(first, episode["instruction"], camera, state0[:3]),
                                    reference=verifier.needs_reference)  # fmt: skip
            except PlanRejected:
                continue
        try:
            verifier.reset(episode["instruction"], first, plan, camera, state0)
        except ValueError:
            continue
        for i, row in enumerate(rows):
            if row["candidates"] is not None:
                n = len(row["candidates"])
                chunks = np.asarray(row["candidates"], dtype=float).reshape(n, -1, 7)
                rgb = decode_png(row["frame_png"])
                context = VerifierContext(np.asarray(row["state"], dtype=float), rgb, i, horizon)
                scores = np.asarray(verifier.score(context, chunks).scores, dtype=float)
                out.append({"episode_id": episode_id, "decision": row["decision"], "scores": scores.tolist(),
                            "oracle": row["oracle"], "chosen": select_best(scores)})  # fmt: skip
            if i + 1 < len(rows):
                after = rows[i + 1]
                # None where an evaluation kept only its decisions' frames (evaluate.frames), as it ran
                frame = decode_png(after["frame_png"]) if after["frame_png"] else None
                verifier.observe(ExecutedStep(np.asarray(row["action"], dtype=float),
                                              np.asarray(after["state"], dtype=float), frame, i + 1))  # fmt: skip
    return out
