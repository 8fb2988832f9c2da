"""Run the scripted expert for whole episodes: the demonstrations of pretraining and the suite's self-check."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from veritas_core.analysis.stats import rate_with_interval
from veritas_core.envs.tabletop.corpus import CORPUS
from veritas_core.envs.tabletop.env import TabletopEnv, clip_action
from veritas_core.envs.tabletop.expert import ExpertStyle, ScriptedExpert
from veritas_core.envs.tabletop.tasks import TASKS
from veritas_core.envs.workers import map_in_workers


@dataclass
class ExpertEpisode:
    task: str
    layout_label: str
    success: bool  # at the final step: the reported metric
    first_success_step: int | None
    length: int
    failure_reason: str | None
    idle_from: int | None  # first step at which the expert had finished (retreated) and only held still
    final_info: dict
    states: np.ndarray  # (T + 1, STATE_DIM)
    actions: np.ndarray  # (T, ACTION_DIM), as executed (after the env's clipping)
    frames: list[np.ndarray] = field(default_factory=list)  # (T + 1) RGB frames when kept


def run_expert_episode(
    env: TabletopEnv,
    *,
    layout: int | None = None,
    seed: int | None = None,
    noise: float = 0.0,
    expert_seed: int = 0,
    keep_frames: bool = False,
    styled: bool = False,
) -> ExpertEpisode:
    """One expert episode; `styled` draws an operator's strategy (ExpertStyle) from `expert_seed`."""
    obs = env.reset(layout=layout, seed=seed)
    style = None
    if styled:
        style = ExpertStyle.draw(np.random.default_rng([expert_seed, 31]), env.task.source, env.task.target)
    expert = ScriptedExpert(env.task, noise=noise, seed=expert_seed, style=style)
    states, actions, frames = [obs.state], [], [obs.rgb] if keep_frames else []
    idle_from = None
    while True:
        action = expert.act(obs)
        if idle_from is None and expert.phase == "idle":
            idle_from = obs.t
        clip_action(action)  # record what the robot executed, not what the expert asked for
        result = env.step(action)
        obs = result.observation
        actions.append(action)
        states.append(obs.state)
        if keep_frames:
            frames.append(obs.rgb)
        if result.done:
            break
    info = result.info
    return ExpertEpisode(
        task=env.task.name,
        layout_label=env.layout.label,
        success=bool(info["success"]),
        first_success_step=info["first_success_step"],
        length=obs.t,
        failure_reason=info.get("failure_reason"),
        idle_from=idle_from,
        final_info=info,
        states=np.stack(states),
        actions=np.stack(actions),
        frames=frames,
    )


def expert_success_job(
    task: str, layouts: list[int], seeds: list[int], noise: float = 0.0, styled: bool = False
) -> list[tuple[str, bool, str | None]]:
    """Worker job: run the expert on fixed `layouts` and random `seeds` of one task, without rendering.
    Returns (layout label, success at the final step, failure reason) per episode."""
    env = TabletopEnv(task, render=False)
    results = []
    for kind, values in (("layout", layouts), ("seed", seeds)):
        for value in values:
            episode = run_expert_episode(env, noise=noise, expert_seed=value, styled=styled, **{kind: value})
            results.append((episode.layout_label, episode.success, episode.failure_reason))
    env.close()
    return results


def expert_success_report(
    seeds: int = 100, noise: float = 0.0, workers: int = 2, fixed: int | None = None, corpus: bool = False
) -> dict:
    """Expert success per task on the fixed configurations (all 24, or the first `fixed`) and on `seeds` random
    layouts, with 95% CIs and the failures listed. Jobs are (task, a third of the layouts) on spawned workers.
    `corpus`: every pretraining-corpus pair instead of the evaluation tasks, each episode by a styled operator."""
    tasks = CORPUS if corpus else TASKS
    jobs = []
    for name, task in tasks.items():
        half = seeds // 2
        jobs += [
            (name, list(range(task.n_fixed_layouts if fixed is None else fixed)), [], noise, corpus),
            (name, [], list(range(half)), noise, corpus),
            (name, [], list(range(half, seeds)), noise, corpus),
        ]
    episodes: dict[str, dict[str, list]] = {name: {"fixed": [], "random": []} for name in tasks}
    for (name, *_), outcome in zip(jobs, map_in_workers(expert_success_job, jobs, workers), strict=True):
        episodes[name]["fixed"] += [e for e in outcome if "/fixed/" in e[0]]
        episodes[name]["random"] += [e for e in outcome if "/random/" in e[0]]
    report: dict = {"noise": noise, "seeds_per_task": seeds, "styled": corpus, "tasks": {}}
    for name, splits in episodes.items():
        entry = report["tasks"][name] = {}
        for split, outcome in splits.items():
            wins = sum(ok for _, ok, _ in outcome)
            entry[split] = rate_with_interval(wins, len(outcome)) if outcome else None
            entry[f"{split}_failures"] = [(label, reason) for label, ok, reason in outcome if not ok]
    return report
