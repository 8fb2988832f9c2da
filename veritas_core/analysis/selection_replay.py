"""Selection rules replayed offline on audited decisions: what each rule would have picked among the logged
candidates, what that pick was worth by the privileged lookahead's potential, and how many candidates it drew.

Why offline: a live comparison of a rule costs a few hundred audited episodes per condition (about 10 minutes per
rule per profile here); every audited decision already holds the N candidates, a learned verifier's ensemble can
score them again, and the lookahead's potential of each says what choosing it was worth. So a grid of rules
(including ones that draw fewer candidates) is replayed on the same decisions in seconds.

What it measures, per rule and per number of candidates n (the first n of the N logged; candidates are
independent draws of the policy, and candidate 0 is the plain policy's own sample, so the first n are an honest
draw of n):
- `gain`: the mean potential of the pick minus candidate 0's (potential units: envs/tabletop/potential.py's stage
  bands, failed < 0 <= reach < 2 <= grasped < 5.5 <= released < 6 <= success), with a 95% interval resampling
  whole episodes;
- `efficiency`: gain over the oracle's gain among the same candidates (max potential minus candidate 0's);
- `harm`: the share of decisions whose pick is worse than candidate 0 (what best-of-N's over-optimisation costs);
- `stage_up` / `stage_down`: the share whose pick reaches a better / worse stage than candidate 0;
- `drawn`: candidates drawn and scored per decision (the compute the rule spends, relative to one generator call
  of N).

What it does not measure: success. The trajectory is the logged one, so a pick's later consequences are not
replayed; the live N sweep and the verifier comparison measure success.

Rules (`RULE_GRID`; the first four are the counterfactual verifier's own, veritas_core/verifiers/counterfactual.py):
- `argmax`, `lcb`, `worst`, `conservative`: as the verifier applies them;
- `soft:T`: soft best-of-N, candidate i with probability softmax(mean_i / T) (the replay takes the expectation,
  not a draw);
- `adaptive:n0`: draw n0 candidates, apply `conservative`; only where it keeps the policy's own sample (no
  candidate is confidently better) draw the rest and apply it again. Spends less where the first draws already
  hold a sure improvement.

The trace combined with a predicted outcome (`trace`, item 4 of the steering issue): the paper's VERITAS score of
each candidate (its pixel trace, replayed with the offline planner on the logged frames) added to the student's
ensemble mean, each standardised within the decision, at weights w (score = student + w * trace; w = inf is the
trace alone), picked by argmax, with its rank agreement (Kendall tau-b) with the lookahead.

Calibration (`calibration`): for the candidate with the best ensemble mean, the share of members that score it
above candidate 0 (a vote in 0..1), against the share of those decisions where the lookahead finds it better
(and worse). A calibrated vote of 0.8 is right about 80% of the time.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import replace

import numpy as np

from veritas_core.analysis.audit import kendall_tau_b, replay_scores
from veritas_core.data.store import labelled_ids
from veritas_core.envs.tabletop.potential import stage_of
from veritas_core.verifiers import make_verifier
from veritas_core.verifiers.counterfactual import (
    CounterfactualSettings,
    load_counterfactual,
    select_scores,
    store_decisions,
    train_counterfactual,
)

# The grid replayed by default; fixed before any replay was run, and reported whole (no rule is chosen on it).
RULE_GRID = ("argmax", "lcb", "worst", "conservative", "soft:0.25", "soft:1.0", "adaptive:2", "adaptive:4")
SPREAD, MARGIN = 1.0, 0.05  # the counterfactual verifier's defaults


def pick_weights(members: np.ndarray, rule: str, spread: float = SPREAD, margin: float = MARGIN):
    """For one decision's (M, n) member scores: (weights over the n candidates summing to 1, candidates drawn).
    A deterministic rule puts weight 1 on its pick (ties to the lowest index, as steering does)."""
    n = members.shape[1]
    name, _, arg = rule.partition(":")
    if name == "soft":
        temperature = float(arg)
        z = members.mean(axis=0) / temperature
        w = np.exp(z - z.max())
        return w / w.sum(), n
    if name == "adaptive":
        first = min(int(arg), n)
        chosen = int(np.argmax(select_scores(members[:, :first], "conservative", spread, margin)))
        if chosen != 0 or first == n:
            return np.eye(n)[chosen], first
        return np.eye(n)[int(np.argmax(select_scores(members, "conservative", spread, margin)))], n
    return np.eye(n)[int(np.argmax(select_scores(members, name, spread, margin)))], n


def _ratio_interval(episodes: np.ndarray, top: np.ndarray, bottom: np.ndarray, resamples: int = 2000,
                    seed: int = 0):  # fmt: skip
    """95% percentile interval of sum(top) / sum(bottom), resampling whole episodes."""
    keys, inverse = np.unique(episodes, return_inverse=True)
    tops, bottoms = np.bincount(inverse, top, len(keys)), np.bincount(inverse, bottom, len(keys))
    idx = np.random.default_rng(seed).integers(0, len(keys), (resamples, len(keys)))
    with np.errstate(invalid="ignore", divide="ignore"):
        ratios = tops[idx].sum(axis=1) / bottoms[idx].sum(axis=1)
    ratios = ratios[np.isfinite(ratios)]
    if not len(ratios):
        return None, None
    low, high = np.percentile(ratios, [2.5, 97.5])
    return float(low), float(high)


def _pick_figures(gains: np.ndarray, oracle_gain: np.ndarray, episode_of: np.ndarray) -> dict:
    """Mean gain of the picks over candidate 0 and its share of the oracle's, each with its episode interval."""
    return {"gain": float(gains.mean()), "gain_ci95": _ratio_interval(episode_of, gains, np.ones(len(gains))),
            "efficiency": float(gains.sum() / oracle_gain.sum()) if oracle_gain.sum() > 0 else None,
            "efficiency_ci95": _ratio_interval(episode_of, gains, oracle_gain)}  # fmt: skip


def replay_rules(members: list[np.ndarray], potentials: list[np.ndarray], episodes: list[str],
                 rules: tuple[str, ...] = RULE_GRID, n_values: tuple[int, ...] = (2, 4, 8)) -> dict:  # fmt: skip
    """members[i]: decision i's (M, N_i) ensemble scores; potentials[i]: its (N_i,) lookahead potentials (finite);
    episodes[i]: the episode it belongs to. Returns {n: {rule: metrics}} for every n at most the decisions'
    candidate count (a decision with fewer candidates than n is left out of that n)."""
    out: dict[str, dict] = {}
    for n in n_values:
        rows = [(m[:, :n], p[:n], e) for m, p, e in zip(members, potentials, episodes, strict=True) if len(p) >= n]
        if not rows:
            continue
        episode_of = np.array([e for _, _, e in rows], dtype=object)
        oracle_gain = np.array([p.max() - p[0] for _, p, _ in rows])
        per_rule = {}
        for rule in rules:
            gains, harms, ups, downs, drawn = [], [], [], [], []
            for m, p, _ in rows:
                w, spent = pick_weights(m, rule)
                stages = stage_of(p)
                gains.append(float(w @ (p - p[0])))
                harms.append(float(w @ (p < p[0] - 1e-9)))
                ups.append(float(w @ (stages > stages[0])))
                downs.append(float(w @ (stages < stages[0])))
                drawn.append(spent)
            per_rule[rule] = {**_pick_figures(np.array(gains), oracle_gain, episode_of), "harm": float(np.mean(harms)),
                              "stage_up": float(np.mean(ups)), "stage_down": float(np.mean(downs)),
                              "drawn": float(np.mean(drawn))}  # fmt: skip
        out[str(n)] = {"decisions": len(rows), "episodes": len(set(episode_of)),
                       "oracle_gain": float(oracle_gain.mean()), "rules": per_rule}  # fmt: skip
    return out


def calibration(members: list[np.ndarray], potentials: list[np.ndarray]) -> list[dict]:
    """Per vote level (share of members scoring the best-mean candidate above candidate 0): decisions, the share
    where the lookahead finds it better, and worse, than candidate 0. Decisions whose best-mean candidate is 0
    itself are left out (nothing is proposed)."""
    by_vote: dict[float, list[tuple[bool, bool]]] = defaultdict(list)
    for m, p in zip(members, potentials, strict=True):
        best = int(np.argmax(m.mean(axis=0)))
        if best == 0:
            continue
        vote = round(float((m[:, best] > m[:, 0]).mean()), 3)
        by_vote[vote].append((bool(p[best] > p[0] + 1e-9), bool(p[best] < p[0] - 1e-9)))
    return [{"vote": vote, "decisions": len(v), "better": float(np.mean([b for b, _ in v])),
             "worse": float(np.mean([w for _, w in v]))} for vote, v in sorted(by_vote.items())]  # fmt: skip


TRACE_WEIGHTS = (0.0, 0.25, 0.5, 1.0, 2.0, float("inf"))


def _standardised(x: np.ndarray) -> np.ndarray:
    spread = x.std()
    return (x - x.mean()) / spread if spread > 0 else np.zeros_like(x)


def trace_combination(members: list[np.ndarray], trace: list[np.ndarray], potentials: list[np.ndarray],
                      episodes: list[str], weights: tuple[float, ...] = TRACE_WEIGHTS) -> dict:  # fmt: skip
    """Per weight w: argmax of standardised student mean + w * standardised trace score (w = inf: the trace alone),
    its gain, efficiency and harm as in `replay_rules`, and its mean tau-b with the potentials."""
    episode_of = np.array(episodes, dtype=object)
    oracle_gain = np.array([p.max() - p[0] for p in potentials])
    out = {}
    for w in weights:
        gains, harms, taus = [], [], []
        for m, t, p in zip(members, trace, potentials, strict=True):
            student, path = _standardised(m.mean(axis=0)), _standardised(np.asarray(t, dtype=float))
            combined = path if np.isinf(w) else student + w * path
            chosen = int(np.argmax(combined))
            gains.append(p[chosen] - p[0])
            harms.append(p[chosen] < p[0] - 1e-9)
            if np.ptp(p) > 0:
                taus.append(kendall_tau_b(combined, p) if np.ptp(combined) > 0 else 0.0)
        out["trace alone" if np.isinf(w) else f"w={w:g}"] = {
            **_pick_figures(np.array(gains), oracle_gain, episode_of), "harm": float(np.mean(harms)),
            "kendall_tau": float(np.mean([t for t in taus if t is not None])),
        }  # fmt: skip
    return out


def decision_keys(store, episode_ids: list[str], version: int | None = None) -> list[tuple[str, int]]:
    """(episode id, decision) of each decision `store_decisions` returns, in its order (the same filter)."""
    steps = store.steps(list(episode_ids), version, columns=["decision", "candidates", "oracle"])
    return [(r["episode_id"], r["decision"]) for r in steps.to_pylist() if r["candidates"] is not None and r["oracle"]]


def ensemble_scores(model, decisions) -> list[np.ndarray]:
    """The ensemble's (M, N_i) scores of every decision of a `Decisions` (padding left out)."""
    d, width, features = decisions.x.shape
    flat = model.predict(decisions.x.reshape(d * width, features)).reshape(-1, d, width)
    return [flat[:, i, decisions.mask[i]] for i in range(d)]


def replay_store(store, episode_ids: list[str], model_path: str, version: int | None = None,
                 rules: tuple[str, ...] = RULE_GRID, n_values: tuple[int, ...] = (2, 4, 8),
                 trace=None) -> dict:  # fmt: skip
    """The replay on the audited decisions of `episode_ids`, scored by the counterfactual model at `model_path`.
    `trace`: {(episode id, decision): the trace verifier's scores of its candidates} (`trace_scores`) to measure
    the trace combined with the student (`trace_combination`)."""
    model, camera, k, meta = load_counterfactual(model_path)
    decisions = store_decisions(store, episode_ids, camera, k, version)
    if len(decisions) == 0:
        raise ValueError(f"none of the {len(episode_ids)} episodes is audited: nothing to replay")
    members = ensemble_scores(model, decisions)
    potentials = [decisions.potential[i, decisions.mask[i]] for i in range(len(decisions))]
    episodes = list(decisions.episode)
    combined = None
    if trace is not None:
        keys = decision_keys(store, episode_ids, version)
        if len(keys) != len(decisions) or [e for e, _ in keys] != episodes:
            raise ValueError("the trace replay and the student's decisions disagree on which decisions exist")
        kept = [i for i, key in enumerate(keys) if key in trace]  # an episode whose plan was rejected has none
        combined = {"decisions": len(kept), **trace_combination([members[i] for i in kept],
                                                                [trace[keys[i]] for i in kept],
                                                                [potentials[i] for i in kept],
                                                                [episodes[i] for i in kept])}  # fmt: skip
    return {"model": meta.get("model_id"), "trained_on_episodes": meta.get("episodes"),
            "decisions": len(decisions), "episodes": len(set(episodes)), "members": int(members[0].shape[0]),
            "spread": SPREAD, "margin": MARGIN, "rules": list(rules),
            "by_n": replay_rules(members, potentials, episodes, rules, n_values),
            "calibration": calibration(members, potentials), "trace": combined}  # fmt: skip


def trace_scores(store, episode_ids: list[str], version: int | None, camera, planner,
                 preset: str | None = None) -> dict[tuple[str, int], np.ndarray]:  # fmt: skip
    """VERITAS (the paper form, or a preset such as `informative`) replayed on the logged decisions: its scores
    per decision."""
    make = lambda: make_verifier("veritas", preset=preset)  # noqa: E731
    rows = replay_scores(store, episode_ids, make, lambda task: camera, planner, version)
    return {(r["episode_id"], r["decision"]): np.asarray(r["scores"], dtype=float) for r in rows}


def steered_episodes(store, model: str, checkpoint: str | None = None, split: str | None = None,
                     batches: list[str] | None = None, version: int | None = None) -> list[str]:  # fmt: skip
    """The audited episodes a counterfactual model (`model`, as conditions name it: `learned/...pt`) steered,
    optionally of one checkpoint id, one split (`test`, `eval` for the development layouts) and some batches."""
    rows = store.episodes(version, frames=False).select(
        ["episode_id", "batch_id", "checkpoint_id", "verifier_params", "split", "audit_s"]).to_pylist()  # fmt: skip
    audited = labelled_ids(store, rows)  # at collection or by replay since
    return [r["episode_id"] for r in rows
            if model in (r["verifier_params"] or "") and r["episode_id"] in audited
            and (checkpoint is None or r["checkpoint_id"] == checkpoint) and (split is None or r["split"] == split)
            and (not batches or r["batch_id"] in batches)]  # fmt: skip


def subset(decisions, episodes: set[str]):
    """The decisions of some episodes only."""
    keep = np.array([e in episodes for e in decisions.episode])
    return replace(decisions, x=decisions.x[keep], potential=decisions.potential[keep], mask=decisions.mask[keep],
                   episode=decisions.episode[keep])  # fmt: skip


def ranking_figures(model, decisions) -> dict:
    """A model's ranking of held-out decisions: argmax and conservative replayed at the full N, and the mean tau-b
    of the ensemble mean with the potentials over decisions where the potentials differ."""
    members = ensemble_scores(model, decisions)
    potentials = [decisions.potential[i, decisions.mask[i]] for i in range(len(decisions))]
    n = max(len(p) for p in potentials)
    replay = replay_rules(members, potentials, list(decisions.episode), ("argmax", "conservative"), (n,))[str(n)]
    taus = [kendall_tau_b(m.mean(axis=0), p) if np.ptp(m.mean(axis=0)) > 0 else 0.0
            for m, p in zip(members, potentials, strict=True) if np.ptp(p) > 0]  # fmt: skip
    return {"kendall_tau": float(np.mean([t for t in taus if t is not None])), "decisions": len(decisions),
            **{rule: replay["rules"][rule] for rule in ("argmax", "conservative")}}  # fmt: skip


def label_scaling(store, train_sets: dict[str, list[str]], test_ids: list[str], camera, version: int | None = None,
                  steps: int = 2000, seed: int = 0) -> dict:  # fmt: skip
    """The counterfactual student trained on each of `train_sets` (name -> audited episode ids), all scored on the
    same held-out audited decisions: does it rank better with more simulator labels?"""
    settings = CounterfactualSettings(steps=steps, seed=seed)
    test = store_decisions(store, test_ids, camera, settings.k, version)
    out = {"test_decisions": len(test), "test_episodes": len(set(test.episode)), "students": {}}
    for name, ids in train_sets.items():
        data = store_decisions(store, ids, camera, settings.k, version)
        model, _ = train_counterfactual(data, settings)
        out["students"][name] = {"train_episodes": len(set(data.episode)), "train_decisions": len(data),
                                 **ranking_figures(model, test)}  # fmt: skip
    return out
