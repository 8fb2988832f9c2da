"""PRIVILEGED reference: how well the counterfactual student can rank the candidates when it is also given the
simulator's state, to tell which link holds its ranking near tau 0.4 (its inputs, or what can be learned from
this many decisions at all). A diagnostic that measures headroom: never a verifier, never used to steer or to
select data.

How: every audited episode is re-simulated from its layout by executing its logged actions (MuJoCo is
deterministic; the replay's proprioception is checked against the logged one at every step, `fidelity`), and at
each decision the scene's true state is read: the source's and target's poses, the source relative to the jaws,
the success rule's quantities (grasped by both pads, xy distance, height gap) and the lookahead's current
potential and stage. That vector is appended to the student's own features of every candidate, the same ensemble
is trained on the same collection decisions with the same settings, and both are scored on the same held-out
decisions (rule argmax; veritas_core/analysis/selection_replay.py's figures, and Kendall tau-b). A second
privileged student on half the collection episodes says whether more data would move it.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from veritas_core.analysis.selection_replay import decision_keys, ranking_figures, subset
from veritas_core.envs.tabletop.env import TabletopEnv
from veritas_core.envs.tabletop.potential import stage_potential
from veritas_core.verifiers.counterfactual import CounterfactualSettings, store_decisions, train_counterfactual

STAGES = ("failed", "reach", "grasped", "released", "success")


def scene_state(env) -> np.ndarray:
    """The privileged state of a TabletopEnv now: what the lookahead's potential is computed from."""
    d, task = env.data, env.task
    source, target = env.model.body(task.source).id, env.model.body(task.target).id
    state = env.observe_state()
    m = env.success.measure()
    p = stage_potential(env)
    src, tgt = d.xpos[source], d.xpos[target]
    return np.concatenate([
        src, d.xquat[source], tgt, src - state[:3], tgt - src, d.cvel[source],
        [float(m["grasped"]), float(m["pads_touching"]), m["xy_distance"], float(m["xy_ok"]), m["z_gap"], p.value],
        np.eye(len(STAGES))[STAGES.index(p.stage)],
    ]).astype(float)  # fmt: skip


def resimulate(store, episode_ids: list[str], version: int | None = None) -> tuple[dict, dict]:
    """({(episode id, decision): scene_state at the decision's first step}, fidelity: the largest gap between
    replayed and logged proprioception, per episode). Episodes are replayed in their own env per task."""
    episodes = {r["episode_id"]: r for r in store.episodes(version, frames=False).to_pylist()}
    steps = store.steps(list(episode_ids), version, columns=["t", "decision", "state", "action", "candidates"])
    by_episode: dict[str, list[dict]] = {}
    for row in steps.to_pylist():
        by_episode.setdefault(row["episode_id"], []).append(row)
    envs: dict[str, TabletopEnv] = {}
    states, fidelity = {}, {}
    try:
        for episode_id, rows in by_episode.items():
            e = episodes[episode_id]
            env = envs.get(e["task"]) or envs.setdefault(e["task"], TabletopEnv(e["task"], render=False))
            if e["layout"] is not None:
                env.reset(layout=int(e["layout"]))
            else:
                env.reset(seed=int(e["seed"]))
            gap = 0.0
            for row in sorted(rows, key=lambda r: r["t"]):
                gap = max(gap, float(np.abs(env.observe_state() - np.asarray(row["state"])).max()))
                if row["candidates"] is not None:
                    states[(episode_id, row["decision"])] = scene_state(env)
                if env.step(np.asarray(row["action"], dtype=float)).done:
                    break
            fidelity[episode_id] = gap
    finally:
        for env in envs.values():
            env.close()
    return states, fidelity


def with_scene_state(decisions, keys: list[tuple[str, int]], states: dict):
    """The decisions with each decision's scene state appended to every candidate's features."""
    extra = np.stack([states[k] for k in keys])
    tiled = np.broadcast_to(extra[:, None, :], (*decisions.x.shape[:2], extra.shape[1]))
    return replace(decisions, x=np.concatenate([decisions.x, tiled], axis=-1))


def input_ceiling(store, train_ids: list[str], test_ids: list[str], camera, version: int | None = None,
                  steps: int = 2000, seed: int = 0) -> dict:  # fmt: skip
    """The student and the privileged-input student trained on `train_ids`' audited decisions, scored on
    `test_ids`' (see the module docstring)."""
    settings = CounterfactualSettings(steps=steps, seed=seed)
    out: dict = {"privileged": True, "settings": {"steps": steps, "members": settings.members, "k": settings.k}}
    data, states, fidelity = {}, {}, {}
    for split, ids in (("train", train_ids), ("test", test_ids)):
        data[split] = store_decisions(store, ids, camera, settings.k, version)
        keys = decision_keys(store, ids, version)
        if len(keys) != len(data[split]):
            raise ValueError(f"{split}: the decisions read twice disagree ({len(keys)} vs {len(data[split])})")
        found, gaps = resimulate(store, ids, version)
        states[split], fidelity[split] = with_scene_state(data[split], keys, found), gaps
        out[f"{split}_decisions"], out[f"{split}_episodes"] = len(data[split]), len(set(data[split].episode))
        out[f"fidelity_{split}_max"] = max(gaps.values())
    half = set(sorted(set(data["train"].episode))[::2])
    students = {"student (camera inputs)": data, "student + scene state (privileged)": states,
                "student + scene state, half the episodes (privileged)":
                    {"train": subset(states["train"], half), "test": states["test"]}}  # fmt: skip
    out["students"] = {}
    for name, split in students.items():
        model, _ = train_counterfactual(split["train"], settings)
        out["students"][name] = ranking_figures(model, split["test"])
    return out
