"""Run the scripted expert for whole episodes: the demonstrations of pretraining and the suite's self-check."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from veritas_core.envs.tabletop.env import TabletopEnv, clip_action
from veritas_core.envs.tabletop.expert import ExpertStyle, ScriptedExpert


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
